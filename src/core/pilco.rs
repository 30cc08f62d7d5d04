//! The PILCO learning loop (MATH.md §9; PILCO `base/learnPolicy.m`,
//! `base/rollout.m` and the scenarios' `*_learn.m`).
//!
//! 1. `initial_rollouts` rollouts with uniformly random actions;
//! 2. per iteration: train the dynamics model on all transitions so far;
//!    optimise the policy on J(ψ) from x_0 ~ N(μ_0, Σ_0), warm-starting from
//!    the previous parameters (and, if asked, also from `fresh_starts` newly
//!    drawn random policies, keeping whichever reaches the lowest J); roll
//!    the policy out on the plant; record the actual cost-to-go (true
//!    states) beside the predicted one; add the new transitions.
//!
//! Fresh starts are pilcod's addition to PILCO's warm-started search: a
//! warm start follows the previous policy into whatever local minimum of J
//! it was near (a pendulum that swings but never catches, whose cost the
//! model predicts correctly), while a policy drawn afresh and optimised
//! under the current model can find the swing-up the data now supports.
//! They cost one more policy optimisation each per iteration.
//!
//! The core knows nothing of the simulators: a [`Plant`] runs rollouts and a
//! [`ModelTrainer`] trains models; the experiment layer, outside the core,
//! adapts the built-in systems (`src/sim`) and model methods
//! (`crate::core::dynamics`) to them.
//! Cancellation is checked between stages and inside training and
//! optimisation; progress is reported per stage.
//!
//! **Checkpoints.** After the random rollouts and after every finished
//! iteration the loop hands its whole state to a callback as a
//! [`LoopCheckpoint`]: the report so far (whose rollouts are the dataset,
//! and whose iterations hold each model's hyperparameters), the policy
//! parameters (the next warm start) and the plant's random state. Nothing
//! else carries over between iterations — the trainer starts every model
//! from the data (MATH.md §1), fresh-start and sparse-subset seeds depend
//! only on the run's seed and the iteration — so [`resume_learning_loop`]
//! from a checkpoint of iteration k computes iterations k + 1 … exactly as
//! the uninterrupted run did, bit for bit (wall-clock timings aside). The
//! checkpoint is plain values with serde derives; its callers choose where
//! it is stored.

use std::time::Instant;

use nalgebra::{DMatrix, DVector};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::CoreError;
use super::data::Transitions;
use super::dynamics::Dynamics;
use super::moments::{Gaussian, GaussianBlock, ParametricBlock};
use super::optimize::{Budget, OptimReport, Options, minimize};
use super::particles::{ParticleEvaluator, PolicyEvaluation};
use super::propagate::{Controller, Propagator, Trajectory};
use super::relations::{LearnedFit, RelationDiagnostics};

/// Optimises a policy's parameters ψ to minimise J(ψ) = Σ_{t=1..H} E[c(x_t)]
/// under `dynamics` from x_0 (PILCO `learnPolicy.m`), warm-starting from the
/// policy's current parameters, with the shared optimiser
/// ([`minimize`], its safe first step). `progress(evaluations, best J)`
/// follows every evaluation. On success the policy holds the best ψ
/// found; on error (including cancellation) its parameters are restored.
#[allow(clippy::too_many_arguments)]
pub fn optimize_policy(
    dynamics: &dyn Dynamics,
    policy: &mut Controller,
    cost: &dyn GaussianBlock,
    x0: &Gaussian,
    horizon: usize,
    budget: &Budget,
    progress: &mut dyn FnMut(u64, f64),
    cancel: &dyn Fn() -> bool,
) -> Result<OptimReport, CoreError> {
    let moments = PolicyEvaluation::MOMENT_MATCHING;
    let problem = PolicyProblem {
        dynamics,
        cost,
        x0,
        horizon,
        evaluation: &moments,
    };
    optimize_policy_on(&problem, policy, budget, progress, cancel)
}

/// What a policy is optimised on: the model, the cost, x_0, H and how J is
/// evaluated.
#[derive(Clone, Copy)]
pub struct PolicyProblem<'a> {
    pub dynamics: &'a dyn Dynamics,
    pub cost: &'a dyn GaussianBlock,
    pub x0: &'a Gaussian,
    pub horizon: usize,
    pub evaluation: &'a PolicyEvaluation,
}

/// [`optimize_policy`] with the evaluation chosen: moment matching (PILCO),
/// or particles through the model ([`ParticleEvaluator`], which needs the
/// model's point predictions: a [`crate::core::dynamics::DynamicsModel`]).
pub fn optimize_policy_on(
    problem: &PolicyProblem<'_>,
    policy: &mut Controller,
    budget: &Budget,
    progress: &mut dyn FnMut(u64, f64),
    cancel: &dyn Fn() -> bool,
) -> Result<OptimReport, CoreError> {
    let PolicyProblem {
        dynamics,
        cost,
        x0,
        horizon,
        evaluation,
    } = *problem;
    let particles = match evaluation {
        PolicyEvaluation::MomentMatching { .. } => None,
        PolicyEvaluation::Particles(options) => {
            let model = dynamics.point_model().ok_or_else(|| {
                CoreError::InvalidSpec(
                    "particle policy evaluation needs a GP dynamics model".into(),
                )
            })?;
            Some(ParticleEvaluator::new(model, cost, x0, horizon, options)?)
        }
    };
    let start = policy.params();
    let result = {
        let policy = &mut *policy;
        let mut objective = |p: &DVector<f64>| -> Result<(f64, DVector<f64>), CoreError> {
            policy.set_params(p)?;
            if let Some(ev) = &particles {
                let vg = ev.value_and_gradient(policy)?;
                return Ok((vg.value, vg.gradient));
            }
            let vg = moment_propagator(dynamics, &*policy, cost, evaluation)?
                .value_and_gradient(x0, horizon)?;
            Ok((vg.value, vg.gradient))
        };
        minimize(
            &mut objective,
            &start,
            &Options::safe_first_step(budget),
            &mut |p| progress(p.evaluations, p.best_value),
            cancel,
        )
    };
    match result {
        Ok(r) => {
            policy.set_params(&r.params)?;
            Ok(r)
        }
        Err(e) => {
            policy.set_params(&start)?;
            Err(e)
        }
    }
}

/// The propagator moment matching scores a policy with under `evaluation`:
/// with half the model's learned measurement-noise variance on the
/// policy's input when it asks for it
/// ([`PolicyEvaluation::policy_input_noise`],
/// [`Propagator::with_policy_input_noise`]), which needs the model's
/// noise ([`Dynamics::point_model`]); otherwise the policy sees x.
pub fn moment_propagator<'a>(
    dynamics: &'a dyn Dynamics,
    policy: &'a Controller,
    cost: &'a dyn GaussianBlock,
    evaluation: &PolicyEvaluation,
) -> Result<Propagator<'a>, CoreError> {
    let prop = Propagator::new(dynamics, policy, Some(cost))?;
    if !evaluation.policy_input_noise() {
        return Ok(prop);
    }
    let model = dynamics.point_model().ok_or_else(|| {
        CoreError::InvalidSpec(
            "moment matching with policy input noise needs a GP dynamics model".into(),
        )
    })?;
    prop.with_policy_input_noise(model.measurement_noise_var() / 2.0)
}

/// One rollout on the plant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// What the learner trains on: observed (y_t, u_t, y_{t+1}), T rows.
    pub transitions: Transitions,
    /// True states x_0 … x_T, (T + 1) × D.
    pub true_states: DMatrix<f64>,
    /// Applied actions u_0 … u_{T−1}, T × U.
    pub actions: DMatrix<f64>,
    /// True costs c(x_0) … c(x_T) (T + 1).
    pub costs: Vec<f64>,
    /// Whether the plant judged the task solved by this rollout.
    pub solved: bool,
}

impl Episode {
    /// T, the number of steps taken.
    pub fn steps(&self) -> usize {
        self.actions.nrows()
    }

    /// Actual cost-to-go over a horizon H: Σ_{t=1..T} c(x_t), plus the
    /// maximal cost 1 for each of the H − T steps a rollout that stopped
    /// early (a fallen unicycle) did not take, so that falling never pays.
    pub fn cost_to_go(&self, horizon: usize) -> f64 {
        let taken: f64 = self.costs.iter().skip(1).sum();
        taken + horizon.saturating_sub(self.steps()) as f64
    }
}

/// A deterministic policy as a plant runs it: observed state (D) → action (U).
pub type PolicyFn<'a> = dyn FnMut(&DVector<f64>) -> Result<DVector<f64>, CoreError> + 'a;

/// A system the loop can run policies on (a simulator, or a real plant).
pub trait Plant {
    /// D.
    fn state_dim(&self) -> usize;
    /// U.
    fn action_dim(&self) -> usize;
    /// The rollout horizon H (steps).
    fn horizon(&self) -> usize;
    /// x_0 ~ N(μ_0, Σ_0), the start of every rollout and of the prediction.
    fn initial_state(&self) -> Gaussian;
    /// Runs `policy` (observed state → action) for up to `horizon` steps.
    fn rollout(&mut self, policy: &mut PolicyFn<'_>, horizon: usize) -> Result<Episode, CoreError>;
    /// A rollout with actions uniform in the bounds (MATH.md §9 step 1).
    fn random_rollout(&mut self, horizon: usize) -> Result<Episode, CoreError>;
    /// What later rollouts depend on besides the policy (a simulator's
    /// random generator), for a [`LoopCheckpoint`]. Default: nothing (a
    /// real plant has no state a checkpoint could restore).
    fn state(&self) -> PlantState {
        PlantState::default()
    }
    /// Restores what [`Plant::state`] returned.
    fn restore(&mut self, state: &PlantState) -> Result<(), CoreError> {
        match state.rng {
            None => Ok(()),
            Some(_) => Err(CoreError::InvalidSpec(
                "checkpoint: this plant has no random state to restore".into(),
            )),
        }
    }
}

/// The state of a plant that a checkpoint carries (see [`Plant::state`]).
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct PlantState {
    /// The random generator of noise, initial states and random actions.
    pub rng: Option<RngState>,
}

/// A ChaCha8 generator's exact position: key, stream and word position
/// (`rand_chacha`'s own accessors), so a restored generator continues the
/// same sequence.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    pub seed: [u8; 32],
    pub stream: u64,
    /// The 128-bit word position, high and low halves (JSON numbers are
    /// safest within 64 bits).
    pub word_pos_hi: u64,
    pub word_pos_lo: u64,
}

impl RngState {
    /// Where `rng` is now.
    pub fn of(rng: &ChaCha8Rng) -> Self {
        let pos = rng.get_word_pos();
        Self {
            seed: rng.get_seed(),
            stream: rng.get_stream(),
            word_pos_hi: (pos >> 64) as u64,
            word_pos_lo: pos as u64,
        }
    }

    /// A generator at this position.
    pub fn rng(&self) -> ChaCha8Rng {
        use rand::SeedableRng;
        let mut rng = ChaCha8Rng::from_seed(self.seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(((self.word_pos_hi as u128) << 64) | self.word_pos_lo as u128);
        rng
    }
}

/// A trained dynamics model with what a report needs to know about it.
pub struct TrainedModel {
    pub dynamics: Box<dyn Dynamics>,
    /// "standard", "integral", "derivative", …
    pub method: String,
    /// Per GP output, PILCO's `hyp` layout [log ℓ (A); log α; log σ_ε].
    pub hyperparameters: Vec<Vec<f64>>,
    /// Σ_κ diagonal (variances) of the reconstructed states; empty for the
    /// standard model.
    pub sigma_kappa: Vec<f64>,
    /// Negative log marginal likelihood per output at the optimum.
    pub nlml: Vec<f64>,
    /// How each reconstructed state's relation fits the training data, with
    /// warnings (empty for the standard model).
    pub relations: Vec<RelationDiagnostics>,
    /// Learned relations: (pair, fitted law with standard errors).
    pub learned: Vec<(usize, LearnedFit)>,
}

/// Trains a dynamics model on transitions.
pub trait ModelTrainer {
    /// `cancel()` may be checked during training (→ [`CoreError::Cancelled`]).
    fn train(
        &mut self,
        data: &Transitions,
        cancel: &dyn Fn() -> bool,
    ) -> Result<TrainedModel, CoreError>;
}

/// Draws the parameters ψ of a fresh random policy (the policy's own
/// initialisation) from a seed.
pub type PolicySampler = Box<dyn Fn(u64) -> Result<DVector<f64>, CoreError> + Send + Sync>;

/// Everything the loop runs on. The policy is a [`Controller`] from the
/// state x (D) to the bounded action u (U), and is left holding the last
/// optimised parameters.
pub struct LearningProblem {
    pub plant: Box<dyn Plant + Send>,
    pub trainer: Box<dyn ModelTrainer + Send>,
    pub policy: Controller,
    /// The learning cost c(x) as a block (D → 1).
    pub cost: Box<dyn GaussianBlock + Send + Sync>,
    /// Fresh random policies for [`LoopConfig::fresh_starts`]; `None`: the
    /// loop can only warm-start.
    pub fresh_policy: Option<PolicySampler>,
}

/// Loop settings.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopConfig {
    /// Learning iterations after the random rollouts (the paper: 10).
    pub iterations: usize,
    /// Random rollouts before the first iteration (the paper: 1).
    pub initial_rollouts: usize,
    /// Prediction and rollout horizon H; `None` takes the plant's.
    pub horizon: Option<usize>,
    /// Policy-optimisation budget per start.
    pub budget: Budget,
    /// Policy optimisations per iteration from freshly drawn random
    /// policies, besides the warm start (0: PILCO's warm start only).
    pub fresh_starts: usize,
    /// The most threads the loop's policy search may use (≥ 1; 0 counts as
    /// 1): up to that many starts are optimised at once, each on its own
    /// copy of the controller, and the model's moment matching gets the
    /// rest ([`Dynamics::set_threads`]: threads / concurrent starts).
    /// Results do not depend on it, bit for bit.
    pub threads: usize,
    /// How J is evaluated while the policy is optimised (PILCO: moment
    /// matching). The iteration's predicted cost-to-go in the report is
    /// moment matching's either way, with the policy-input noise when
    /// moment matching is asked to include it ([`moment_propagator`]).
    pub evaluation: PolicyEvaluation,
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self {
            iterations: 10,
            initial_rollouts: 1,
            horizon: None,
            budget: Budget::default(),
            fresh_starts: 0,
            threads: 1,
            evaluation: PolicyEvaluation::MOMENT_MATCHING,
        }
    }
}

/// The seed of fresh start `k` (0-based) of iteration `it`: distinct for
/// every (iteration, start) and reproducible.
fn fresh_seed(it: usize, k: usize) -> u64 {
    (it as u64) << 16 | k as u64
}

/// What the loop is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    RandomRollout,
    Training,
    Optimising,
    Rollout,
}

impl Stage {
    pub fn as_str(self) -> &'static str {
        match self {
            Stage::RandomRollout => "random_rollout",
            Stage::Training => "training",
            Stage::Optimising => "optimising",
            Stage::Rollout => "rollout",
        }
    }
}

/// A progress report: `step` of `of` within the stage (rollouts, or
/// optimiser evaluations out of the budget), with the latest value (the
/// best J while optimising, the actual cost-to-go after a rollout).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    pub stage: Stage,
    /// Learning iteration, 1-based (0 during the random rollouts).
    pub iteration: usize,
    pub iterations: usize,
    pub step: u64,
    pub of: u64,
    pub value: Option<f64>,
}

/// Wall-clock seconds per stage of one iteration.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Timings {
    pub train_s: f64,
    pub optimise_s: f64,
    pub rollout_s: f64,
}

/// One learning iteration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IterationReport {
    /// 1-based.
    pub iteration: usize,
    /// Transitions the model was trained on.
    pub training_set_size: usize,
    pub method: String,
    pub hyperparameters: Vec<Vec<f64>>,
    pub sigma_kappa: Vec<f64>,
    pub nlml: Vec<f64>,
    /// The model's relation diagnostics ([`TrainedModel::relations`]).
    #[serde(default)]
    pub relations: Vec<RelationDiagnostics>,
    /// The model's learned relations ([`TrainedModel::learned`]).
    #[serde(default)]
    pub learned: Vec<(usize, LearnedFit)>,
    /// The optimisation whose policy was kept.
    pub optimisation: OptimReport,
    /// Which start it was: 0 the warm start, k the k-th fresh start.
    pub chosen_start: usize,
    /// The J each start reached (warm start first).
    pub start_values: Vec<f64>,
    /// Evaluations over all starts.
    pub total_evaluations: u64,
    /// ψ after optimisation.
    pub policy_params: DVector<f64>,
    /// The model's prediction under the optimised policy from x_0.
    pub predicted: Trajectory,
    /// J(ψ) = Σ_{t=1..H} E[c(x_t)].
    pub predicted_cost_to_go: f64,
    /// Σ_{t=1..H} std[c(x_t)] (an upper bound on the spread of the
    /// cost-to-go: see [`Trajectory::cost_to_go_std_bound`]).
    pub predicted_cost_to_go_std: f64,
    /// The rollout of the optimised policy.
    pub actual: Episode,
    /// [`Episode::cost_to_go`] over H on the true states.
    pub actual_cost_to_go: f64,
    pub solved: bool,
    pub timings: Timings,
}

/// The whole run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoopReport {
    pub horizon: usize,
    pub initial_rollouts: Vec<Episode>,
    pub iterations: Vec<IterationReport>,
}

impl LoopReport {
    /// The actual cost-to-go of the random rollouts (mean).
    pub fn random_cost_to_go(&self) -> f64 {
        let n = self.initial_rollouts.len().max(1) as f64;
        self.initial_rollouts
            .iter()
            .map(|e| e.cost_to_go(self.horizon))
            .sum::<f64>()
            / n
    }
}

/// Everything a learning loop needs to continue after its random rollouts
/// or a finished iteration (module documentation, "Checkpoints").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoopCheckpoint {
    /// The report so far: the random rollouts and every finished iteration.
    pub report: LoopReport,
    /// ψ after the last finished iteration: the next warm start.
    pub policy_params: DVector<f64>,
    /// The plant after the last rollout.
    pub plant: PlantState,
}

impl LoopCheckpoint {
    /// Learning iterations finished.
    pub fn iterations_done(&self) -> usize {
        self.report.iterations.len()
    }

    /// The dataset at this point: the transitions of the random rollouts and
    /// of every finished iteration's rollout, in the order the loop added
    /// them (checked: shapes and finiteness).
    pub fn data(&self, state_dim: usize, action_dim: usize) -> Result<Transitions, CoreError> {
        let mut data = Transitions::empty(state_dim, action_dim);
        let episodes = self
            .report
            .initial_rollouts
            .iter()
            .chain(self.report.iterations.iter().map(|it| &it.actual));
        for ep in episodes {
            let t = &ep.transitions;
            let t = Transitions::new(t.states.clone(), t.actions.clone(), t.next_states.clone())?;
            data.extend(&t)?;
        }
        Ok(data)
    }

    /// Checks that this checkpoint can continue a loop with `config` (its
    /// horizon, random rollouts and iteration numbering) and a policy of
    /// `n_params` parameters.
    fn check(&self, config: &LoopConfig, horizon: usize, n_params: usize) -> Result<(), CoreError> {
        let bad = |m: String| Err(CoreError::InvalidSpec(format!("checkpoint: {m}")));
        if self.report.horizon != horizon {
            return bad(format!(
                "horizon {} but the loop runs {horizon}",
                self.report.horizon
            ));
        }
        if self.report.initial_rollouts.len() != config.initial_rollouts {
            return bad(format!(
                "{} random rollouts but the loop asks for {}",
                self.report.initial_rollouts.len(),
                config.initial_rollouts
            ));
        }
        if self.iterations_done() > config.iterations {
            return bad(format!(
                "{} iterations done but the loop asks for {}",
                self.iterations_done(),
                config.iterations
            ));
        }
        if let Some((k, it)) =
            (self.report.iterations.iter().enumerate()).find(|(k, it)| it.iteration != k + 1)
        {
            return bad(format!(
                "iteration {} recorded at position {}",
                it.iteration,
                k + 1
            ));
        }
        if self.policy_params.len() != n_params {
            return bad(format!(
                "{} policy parameters but the policy has {n_params}",
                self.policy_params.len()
            ));
        }
        Ok(())
    }
}

/// Receives each [`LoopCheckpoint`] (to store it); an error stops the loop.
pub type CheckpointSink<'a> = dyn FnMut(&LoopCheckpoint) -> Result<(), CoreError> + 'a;

/// What every start of one iteration's policy search shares.
struct ParallelStarts<'a> {
    dynamics: &'a dyn Dynamics,
    cost: &'a (dyn GaussianBlock + Send + Sync),
    x0: &'a Gaussian,
    horizon: usize,
    budget: &'a Budget,
    evaluation: &'a PolicyEvaluation,
}

/// A message from a start's thread: (start, evaluations so far, J).
type StartProgress = (usize, u64, f64);

impl ParallelStarts<'_> {
    /// Optimises start k from `inits[k]` for every k, on 1 + `replicas.len()`
    /// scoped threads: start k runs on controller k mod that count
    /// (`policy` is controller 0), so which thread runs a start depends only
    /// on k and the count, and each start's optimisation is the serial one
    /// (results in order of k, bit for bit the serial loop's). This thread
    /// only relays progress (the sum of the starts' evaluations) and
    /// forwards `cancel()` to the workers through a flag. `policy` is left
    /// at its last start's parameters (the caller sets the chosen ones).
    fn run(
        &self,
        policy: &mut Controller,
        mut replicas: Vec<Controller>,
        inits: &[DVector<f64>],
        progress: &mut dyn FnMut(u64, f64),
        cancel: &dyn Fn() -> bool,
    ) -> Result<Vec<OptimReport>, CoreError> {
        use std::sync::atomic::{AtomicBool, Ordering};
        use std::sync::mpsc;
        let workers = 1 + replicas.len();
        let stop = AtomicBool::new(false);
        let (tx, rx) = mpsc::channel::<StartProgress>();
        let mut slots: Vec<Option<Result<OptimReport, CoreError>>> =
            (0..inits.len()).map(|_| None).collect();
        let mut controllers: Vec<&mut Controller> = vec![policy];
        controllers.extend(replicas.iter_mut());
        std::thread::scope(|scope| {
            let stop = &stop;
            let handles: Vec<_> = controllers
                .into_iter()
                .enumerate()
                .map(|(w, ctrl)| {
                    let tx = tx.clone();
                    scope.spawn(move || {
                        let mut done = Vec::new();
                        for k in (w..inits.len()).step_by(workers) {
                            let problem = PolicyProblem {
                                dynamics: self.dynamics,
                                cost: self.cost,
                                x0: self.x0,
                                horizon: self.horizon,
                                evaluation: self.evaluation,
                            };
                            let r = ctrl.set_params(&inits[k]).and_then(|()| {
                                optimize_policy_on(
                                    &problem,
                                    ctrl,
                                    self.budget,
                                    &mut |e, j| {
                                        let _ = tx.send((k, e, j));
                                    },
                                    &|| stop.load(Ordering::Relaxed),
                                )
                            });
                            let failed = r.is_err();
                            done.push((k, r));
                            if failed {
                                stop.store(true, Ordering::Relaxed);
                                break;
                            }
                        }
                        done
                    })
                })
                .collect();
            drop(tx);
            let mut evaluations = vec![0u64; inits.len()];
            loop {
                match rx.recv_timeout(std::time::Duration::from_millis(50)) {
                    Ok((k, e, j)) => {
                        evaluations[k] = e;
                        progress(evaluations.iter().sum(), j);
                    }
                    Err(mpsc::RecvTimeoutError::Timeout) => {}
                    Err(mpsc::RecvTimeoutError::Disconnected) => break,
                }
                if cancel() {
                    stop.store(true, Ordering::Relaxed);
                }
            }
            for h in handles {
                match h.join() {
                    Ok(done) => {
                        for (k, r) in done {
                            slots[k] = Some(r);
                        }
                    }
                    Err(_) => {
                        return Err(CoreError::Optimisation(
                            "a policy-start thread panicked".into(),
                        ));
                    }
                }
            }
            Ok(())
        })?;
        // A start's own error wins over the cancellations it caused in the
        // others (the first in order of k, as the serial loop meets it);
        // then the caller's cancellation.
        let results: Vec<Result<OptimReport, CoreError>> = slots
            .into_iter()
            .map(|r| r.unwrap_or(Err(CoreError::Cancelled)))
            .collect();
        if let Some(Err(e)) = results
            .iter()
            .find(|r| matches!(r, Err(e) if !matches!(e, CoreError::Cancelled)))
        {
            return Err(e.clone());
        }
        if cancel() {
            return Err(CoreError::Cancelled);
        }
        results.into_iter().collect()
    }
}

fn check_cancel(cancel: &dyn Fn() -> bool) -> Result<(), CoreError> {
    if cancel() {
        Err(CoreError::Cancelled)
    } else {
        Ok(())
    }
}

/// Runs MATH.md §9's loop on `problem` (module documentation). `progress` is
/// called at every stage and during optimisation; `cancel()` is checked
/// between stages and inside training and optimisation (→
/// [`CoreError::Cancelled`]). On return the problem's policy holds the last
/// optimised parameters.
pub fn run_learning_loop(
    problem: &mut LearningProblem,
    config: &LoopConfig,
    progress: &mut dyn FnMut(&Progress),
    cancel: &dyn Fn() -> bool,
) -> Result<LoopReport, CoreError> {
    resume_learning_loop(problem, config, None, progress, &mut |_| Ok(()), cancel)
}

/// [`run_learning_loop`] from a checkpoint (`None`: from the start), handing
/// `checkpoint` the loop's state after the random rollouts and after every
/// iteration (module documentation, "Checkpoints"). The problem must be
/// built as the checkpointed run's was (same plant, trainer, policy, cost
/// and seeds); the checkpoint must match `config` (horizon, number of random
/// rollouts, at most `config.iterations` iterations done), and a run may be
/// continued to more iterations than it was first asked for.
pub fn resume_learning_loop(
    problem: &mut LearningProblem,
    config: &LoopConfig,
    resume: Option<LoopCheckpoint>,
    progress: &mut dyn FnMut(&Progress),
    checkpoint: &mut CheckpointSink<'_>,
    cancel: &dyn Fn() -> bool,
) -> Result<LoopReport, CoreError> {
    let plant = problem.plant.as_mut();
    let d = plant.state_dim();
    let u = plant.action_dim();
    if problem.policy.input_dim() != d || problem.policy.output_dim() != u {
        return Err(CoreError::DimensionMismatch {
            what: "policy (state → action) dimensions",
            expected: d + u,
            got: problem.policy.input_dim() + problem.policy.output_dim(),
        });
    }
    let horizon = config.horizon.unwrap_or_else(|| plant.horizon());
    if horizon == 0 {
        return Err(CoreError::InvalidSpec("horizon must be at least 1".into()));
    }
    if config.initial_rollouts == 0 {
        return Err(CoreError::InvalidSpec(
            "at least one random rollout is needed to train the first model".into(),
        ));
    }
    let fresh_policy = match (config.fresh_starts, problem.fresh_policy.as_ref()) {
        (0, _) => None,
        (_, Some(draw)) => Some(draw),
        (_, None) => {
            return Err(CoreError::InvalidSpec(
                "fresh policy starts were asked for but the problem cannot draw a random policy"
                    .into(),
            ));
        }
    };
    let iterations = config.iterations;
    let x0 = plant.initial_state();
    let (mut data, mut state) = match resume {
        Some(state) => {
            state.check(config, horizon, problem.policy.params().len())?;
            plant.restore(&state.plant)?;
            problem.policy.set_params(&state.policy_params)?;
            (state.data(d, u)?, state)
        }
        None => {
            let mut data = Transitions::empty(d, u);
            let mut report = LoopReport {
                horizon,
                initial_rollouts: Vec::new(),
                iterations: Vec::new(),
            };
            for k in 0..config.initial_rollouts {
                check_cancel(cancel)?;
                let ep = plant.random_rollout(horizon)?;
                data.extend(&ep.transitions)?;
                progress(&Progress {
                    stage: Stage::RandomRollout,
                    iteration: 0,
                    iterations,
                    step: k as u64 + 1,
                    of: config.initial_rollouts as u64,
                    value: Some(ep.cost_to_go(horizon)),
                });
                report.initial_rollouts.push(ep);
            }
            let state = LoopCheckpoint {
                report,
                policy_params: problem.policy.params(),
                plant: plant.state(),
            };
            checkpoint(&state)?;
            (data, state)
        }
    };
    for it in state.iterations_done() + 1..=iterations {
        check_cancel(cancel)?;
        let stage = |stage, step, of, value| Progress {
            stage,
            iteration: it,
            iterations,
            step,
            of,
            value,
        };
        progress(&stage(Stage::Training, 0, 1, None));
        let t = Instant::now();
        let mut model = problem.trainer.train(&data, cancel)?;
        let train_s = t.elapsed().as_secs_f64();
        progress(&stage(Stage::Training, 1, 1, None));

        check_cancel(cancel)?;
        let starts = 1 + config.fresh_starts;
        let per_start = config.budget.max_evaluations;
        let of = per_start * starts as u64;
        progress(&stage(Stage::Optimising, 0, of, None));
        let t = Instant::now();
        // Every start's initial ψ, drawn in order: the warm start, then the
        // fresh draws (k > 0 only when fresh starts were asked for, hence
        // drawable).
        let mut inits = vec![problem.policy.params()];
        if let Some(draw) = fresh_policy {
            for k in 1..starts {
                inits.push(draw(fresh_seed(it, k - 1))?);
            }
        }
        let threads = config.threads.max(1);
        let concurrent = threads.min(starts);
        let evaluation = config.evaluation.for_iteration(it);
        let replicas: Option<Vec<Controller>> = (1..concurrent)
            .map(|_| problem.policy.replicate())
            .collect();
        let outcomes = match replicas {
            Some(replicas) if concurrent > 1 => {
                model.dynamics.set_threads(threads / concurrent);
                let starts = ParallelStarts {
                    dynamics: model.dynamics.as_ref(),
                    cost: problem.cost.as_ref(),
                    x0: &x0,
                    horizon,
                    budget: &config.budget,
                    evaluation: &evaluation,
                };
                let mut report =
                    |e: u64, j: f64| progress(&stage(Stage::Optimising, e, of, Some(j)));
                starts.run(&mut problem.policy, replicas, &inits, &mut report, cancel)?
            }
            _ => {
                model.dynamics.set_threads(threads);
                let mut out = Vec::with_capacity(starts);
                let mut total = 0;
                for (k, init) in inits.iter().enumerate() {
                    if k > 0 {
                        problem.policy.set_params(init)?;
                    }
                    let done = total;
                    let on = PolicyProblem {
                        dynamics: model.dynamics.as_ref(),
                        cost: problem.cost.as_ref(),
                        x0: &x0,
                        horizon,
                        evaluation: &evaluation,
                    };
                    let opt = optimize_policy_on(
                        &on,
                        &mut problem.policy,
                        &config.budget,
                        &mut |e, j| progress(&stage(Stage::Optimising, done + e, of, Some(j))),
                        cancel,
                    )?;
                    total += opt.evaluations;
                    out.push(opt);
                }
                out
            }
        };
        let mut best: Option<(usize, OptimReport)> = None;
        let mut start_values = Vec::with_capacity(starts);
        let mut total_evaluations = 0;
        for (k, opt) in outcomes.into_iter().enumerate() {
            total_evaluations += opt.evaluations;
            start_values.push(opt.value);
            if best.as_ref().is_none_or(|(_, b)| opt.value < b.value) {
                best = Some((k, opt));
            }
        }
        let Some((chosen_start, opt)) = best else {
            return Err(CoreError::Optimisation("no policy optimisation ran".into()));
        };
        problem.policy.set_params(&opt.params)?;
        let predicted = moment_propagator(
            model.dynamics.as_ref(),
            &problem.policy,
            problem.cost.as_ref(),
            &evaluation,
        )?
        .trajectory(&x0, horizon)?;
        let optimise_s = t.elapsed().as_secs_f64();

        check_cancel(cancel)?;
        progress(&stage(Stage::Rollout, 0, 1, None));
        let t = Instant::now();
        let policy = &problem.policy;
        let mut act = |y: &DVector<f64>| -> Result<DVector<f64>, CoreError> {
            Ok(policy.moments(y, &DMatrix::zeros(d, d))?.mean)
        };
        let ep = plant.rollout(&mut act, horizon)?;
        let rollout_s = t.elapsed().as_secs_f64();
        let actual_cost_to_go = ep.cost_to_go(horizon);
        progress(&stage(Stage::Rollout, 1, 1, Some(actual_cost_to_go)));
        let training_set_size = data.len();
        data.extend(&ep.transitions)?;
        state.report.iterations.push(IterationReport {
            iteration: it,
            training_set_size,
            method: model.method,
            hyperparameters: model.hyperparameters,
            sigma_kappa: model.sigma_kappa,
            nlml: model.nlml,
            relations: model.relations,
            learned: model.learned,
            optimisation: opt,
            chosen_start,
            start_values,
            total_evaluations,
            policy_params: problem.policy.params(),
            predicted_cost_to_go: predicted.cost_to_go(),
            predicted_cost_to_go_std: predicted.cost_to_go_std_bound(),
            predicted,
            solved: ep.solved,
            actual: ep,
            actual_cost_to_go,
            timings: Timings {
                train_s,
                optimise_s,
                rollout_s,
            },
        });
        state.policy_params = problem.policy.params();
        state.plant = plant.state();
        checkpoint(&state)?;
    }
    Ok(state.report)
}

#[cfg(test)]
mod tests {
    use std::cell::Cell;

    use rand::Rng;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::core::propagate::test_blocks::{test_controller, test_cost, test_dynamics, test_x0};

    /// The test dynamics as a plant: x' = mean of the test model at a point
    /// (deterministic), observations with noise 0.01, cost (1 + cos θ)/2.
    struct TestPlant {
        rng: ChaCha8Rng,
    }

    type NoisyPolicy<'a> =
        dyn FnMut(&DVector<f64>, &mut ChaCha8Rng) -> Result<DVector<f64>, CoreError> + 'a;

    impl TestPlant {
        fn run(
            &mut self,
            policy: &mut NoisyPolicy<'_>,
            horizon: usize,
        ) -> Result<Episode, CoreError> {
            let dynamics = test_dynamics();
            let mut x = DVector::from_column_slice(&[0.1, 0.2]);
            let noise = |x: &DVector<f64>, r: &mut ChaCha8Rng| {
                x.map(|v| v + 0.01 * r.random_range(-1.0..1.0))
            };
            let (mut xs, mut ys, mut us) =
                (vec![x.clone()], vec![noise(&x, &mut self.rng)], vec![]);
            for t in 0..horizon {
                let u = policy(&ys[t], &mut self.rng)?;
                let z = DVector::from_column_slice(&[x[0], x[1], u[0]]);
                x = dynamics.moments(&z, &DMatrix::zeros(3, 3))?.mean;
                us.push(u);
                ys.push(noise(&x, &mut self.rng));
                xs.push(x.clone());
            }
            let rows = |v: &[DVector<f64>]| DMatrix::from_fn(v.len(), v[0].len(), |i, j| v[i][j]);
            let (xs, ys, us) = (rows(&xs), rows(&ys), rows(&us));
            let costs: Vec<f64> = (0..xs.nrows())
                .map(|t| (1.0 + xs[(t, 1)].cos()) / 2.0)
                .collect();
            Ok(Episode {
                transitions: Transitions::new(
                    ys.rows(0, horizon).into_owned(),
                    us.clone(),
                    ys.rows(1, horizon).into_owned(),
                )?,
                true_states: xs,
                actions: us,
                solved: costs.last().is_some_and(|&c| c < 0.1),
                costs,
            })
        }
    }

    impl Plant for TestPlant {
        fn state_dim(&self) -> usize {
            2
        }
        fn action_dim(&self) -> usize {
            1
        }
        fn horizon(&self) -> usize {
            15
        }
        fn initial_state(&self) -> Gaussian {
            Gaussian {
                mean: DVector::from_column_slice(&[0.1, 0.2]),
                cov: DMatrix::identity(2, 2) * 1e-4,
            }
        }
        fn rollout(
            &mut self,
            policy: &mut PolicyFn<'_>,
            horizon: usize,
        ) -> Result<Episode, CoreError> {
            self.run(&mut |y, _| policy(y), horizon)
        }
        fn random_rollout(&mut self, horizon: usize) -> Result<Episode, CoreError> {
            self.run(
                &mut |_, r| Ok(DVector::from_element(1, r.random_range(-2.0..2.0))),
                horizon,
            )
        }
        fn state(&self) -> PlantState {
            PlantState {
                rng: Some(RngState::of(&self.rng)),
            }
        }
        fn restore(&mut self, state: &PlantState) -> Result<(), CoreError> {
            self.rng = state.rng.as_ref().expect("a test plant state").rng();
            Ok(())
        }
    }

    /// "Trains" by returning the true test dynamics (the loop's mechanics,
    /// not the GP, are under test here).
    struct ExactTrainer {
        calls: usize,
    }

    impl ModelTrainer for ExactTrainer {
        fn train(
            &mut self,
            data: &Transitions,
            _cancel: &dyn Fn() -> bool,
        ) -> Result<TrainedModel, CoreError> {
            self.calls += 1;
            assert_eq!(data.len(), 15 * self.calls);
            Ok(TrainedModel {
                dynamics: Box::new(test_dynamics()),
                method: "exact".into(),
                hyperparameters: vec![],
                sigma_kappa: vec![],
                nlml: vec![],
                relations: vec![],
                learned: vec![],
            })
        }
    }

    fn problem() -> LearningProblem {
        LearningProblem {
            plant: Box::new(TestPlant {
                rng: ChaCha8Rng::seed_from_u64(5),
            }),
            trainer: Box::new(ExactTrainer { calls: 0 }),
            policy: test_controller(None),
            cost: Box::new(test_cost()),
            fresh_policy: None,
        }
    }

    /// [`problem`] that can also draw fresh random policies.
    fn problem_with_fresh_policies() -> LearningProblem {
        let mut p = problem();
        let n_params = p.policy.params().len();
        p.fresh_policy = Some(Box::new(move |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            Ok(DVector::from_fn(n_params, |_, _| {
                rng.random_range(-1.0..1.0)
            }))
        }));
        p
    }

    /// The report without its wall-clock timings (the only part of a run
    /// that is not a function of its inputs).
    fn without_timings(mut r: LoopReport) -> LoopReport {
        for it in &mut r.iterations {
            it.timings = Timings::default();
        }
        r
    }

    #[test]
    fn a_loop_resumed_from_any_checkpoint_ends_as_the_uninterrupted_one() {
        // Reference: the uninterrupted run of the same problem. The run is
        // stopped right after the checkpoint of iteration k (its sink
        // fails, as a killed process stops), a new problem is built as a new
        // process would, and the loop resumed from the kept checkpoint must
        // reproduce every later iteration bit for bit — rollouts (the
        // plant's random state), warm starts, fresh starts — and report the
        // same as the run that never stopped, timings aside.
        let config = LoopConfig {
            iterations: 3,
            budget: Budget {
                max_line_searches: 8,
                ..Budget::default()
            },
            fresh_starts: 1,
            ..LoopConfig::default()
        };
        let mut seen = Vec::new();
        let full = resume_learning_loop(
            &mut problem_with_fresh_policies(),
            &config,
            None,
            &mut |_| {},
            &mut |c| {
                seen.push(c.iterations_done());
                Ok(())
            },
            &|| false,
        )
        .unwrap();
        assert_eq!(
            seen,
            vec![0, 1, 2, 3],
            "a checkpoint after the random rollouts and each iteration"
        );
        for k in 0..=3 {
            let mut kept = None;
            let stopped = resume_learning_loop(
                &mut problem_with_fresh_policies(),
                &config,
                None,
                &mut |_| {},
                &mut |c| {
                    kept = Some(c.clone());
                    if c.iterations_done() == k {
                        Err(CoreError::Cancelled)
                    } else {
                        Ok(())
                    }
                },
                &|| false,
            );
            assert_eq!(stopped, Err(CoreError::Cancelled));
            let kept = kept.unwrap();
            assert_eq!(kept.iterations_done(), k);
            assert_eq!(kept.data(2, 1).unwrap().len(), 15 * (k + 1));
            let mut p = problem_with_fresh_policies();
            p.trainer = Box::new(ExactTrainer { calls: k });
            let resumed = resume_learning_loop(
                &mut p,
                &config,
                Some(kept),
                &mut |_| {},
                &mut |_| Ok(()),
                &|| false,
            )
            .unwrap();
            assert_eq!(
                without_timings(resumed),
                without_timings(full.clone()),
                "resumed after {k}"
            );
            assert_eq!(p.policy.params(), full.iterations[2].policy_params);
        }
    }

    #[test]
    fn a_checkpoint_must_match_the_loop() {
        let config = LoopConfig {
            iterations: 1,
            budget: Budget {
                max_line_searches: 3,
                ..Budget::default()
            },
            ..LoopConfig::default()
        };
        let mut kept = None;
        resume_learning_loop(
            &mut problem(),
            &config,
            None,
            &mut |_| {},
            &mut |c| {
                kept = Some(c.clone());
                Ok(())
            },
            &|| false,
        )
        .unwrap();
        let kept = kept.unwrap();
        let resume = |config: &LoopConfig, c: LoopCheckpoint| {
            let mut p = problem();
            p.trainer = Box::new(ExactTrainer { calls: 1 });
            resume_learning_loop(
                &mut p,
                config,
                Some(c),
                &mut |_| {},
                &mut |_| Ok(()),
                &|| false,
            )
        };
        let fails = |r: Result<LoopReport, CoreError>, what: &str| {
            assert!(
                matches!(&r, Err(CoreError::InvalidSpec(m)) if m.contains("checkpoint") && m.contains(what)),
                "{r:?}"
            )
        };
        fails(
            resume(
                &LoopConfig {
                    iterations: 0,
                    ..config.clone()
                },
                kept.clone(),
            ),
            "iterations",
        );
        fails(
            resume(
                &LoopConfig {
                    horizon: Some(10),
                    ..config.clone()
                },
                kept.clone(),
            ),
            "horizon",
        );
        fails(
            resume(
                &LoopConfig {
                    initial_rollouts: 2,
                    ..config.clone()
                },
                kept.clone(),
            ),
            "random rollouts",
        );
        let mut short = kept.clone();
        short.policy_params = DVector::zeros(1);
        fails(resume(&config, short), "policy parameters");
        // A finished run resumes to its own report without computing
        // anything more, and can be continued to more iterations.
        assert_eq!(resume(&config, kept.clone()).unwrap(), kept.report);
        let more = resume(
            &LoopConfig {
                iterations: 2,
                ..config.clone()
            },
            kept.clone(),
        )
        .unwrap();
        assert_eq!(more.iterations.len(), 2);
        assert_eq!(more.iterations[0], kept.report.iterations[0]);
    }

    #[test]
    fn loop_records_each_iteration_and_improves_on_the_true_model() {
        // Reference: with the exact model, the predicted cost-to-go of the
        // optimised policy equals the rollout's up to the small noise, and
        // both fall below the random rollout's.
        let mut p = problem();
        let config = LoopConfig {
            iterations: 2,
            budget: Budget {
                max_line_searches: 15,
                ..Budget::default()
            },
            ..LoopConfig::default()
        };
        let mut stages = Vec::new();
        let r = run_learning_loop(
            &mut p,
            &config,
            &mut |g| stages.push((g.stage, g.iteration)),
            &|| false,
        )
        .unwrap();
        assert_eq!(r.horizon, 15);
        assert_eq!(r.initial_rollouts.len(), 1);
        assert_eq!(r.iterations.len(), 2);
        for (k, it) in r.iterations.iter().enumerate() {
            assert_eq!(it.iteration, k + 1);
            assert_eq!(it.training_set_size, 15 * (k + 1));
            assert_eq!(it.predicted.states.len(), 16);
            assert!((it.predicted_cost_to_go - it.optimisation.value).abs() < 1e-9);
            assert!(
                (it.predicted_cost_to_go - it.actual_cost_to_go).abs()
                    < 0.05 * it.actual_cost_to_go + 0.1,
                "{} vs {}",
                it.predicted_cost_to_go,
                it.actual_cost_to_go
            );
            assert!(it.actual_cost_to_go < r.random_cost_to_go());
        }
        // Warm start: the second optimisation starts where the first ended.
        let (a, b) = (&r.iterations[0], &r.iterations[1]);
        assert!(b.optimisation.initial_value <= a.optimisation.value + 1e-9);
        assert_eq!(p.policy.params(), b.policy_params);
        let order: Vec<Stage> = stages.iter().map(|s| s.0).collect();
        assert_eq!(order[0], Stage::RandomRollout);
        assert!(order.contains(&Stage::Training) && order.contains(&Stage::Optimising));
        assert_eq!(*order.last().unwrap(), Stage::Rollout);
    }

    #[test]
    fn fresh_starts_keep_the_lowest_j_of_all_starts() {
        // Reference: the definition — each iteration optimises from the warm
        // start and from two drawn policies, and keeps the lowest J, which
        // the reported prediction (recomputed from the kept ψ) must equal.
        let mut p = problem();
        let n_params = p.policy.params().len();
        p.fresh_policy = Some(Box::new(move |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            Ok(DVector::from_fn(n_params, |_, _| {
                rng.random_range(-1.0..1.0)
            }))
        }));
        let config = LoopConfig {
            iterations: 2,
            budget: Budget {
                max_line_searches: 10,
                ..Budget::default()
            },
            fresh_starts: 2,
            ..LoopConfig::default()
        };
        let r = run_learning_loop(&mut p, &config, &mut |_| {}, &|| false).unwrap();
        for it in &r.iterations {
            assert_eq!(it.start_values.len(), 3);
            let (k, min) = it.start_values.iter().copied().enumerate().fold(
                (0, f64::INFINITY),
                |a, (k, v)| if v < a.1 { (k, v) } else { a },
            );
            assert_eq!(it.chosen_start, k);
            assert!((it.predicted_cost_to_go - min).abs() < 1e-9);
            assert!(it.total_evaluations > it.optimisation.evaluations);
            // Distinct draws: the three starts do not all end at one value.
            assert!(it.start_values.iter().any(|v| (v - min).abs() > 1e-9));
        }
        assert_eq!(p.policy.params(), r.iterations[1].policy_params);
    }

    #[test]
    fn parallel_starts_give_the_serial_run_bit_for_bit() {
        // Reference: the serial loop (threads = 1). With 2 and 3 threads
        // the three starts of each iteration run on two or three copies of
        // the controller at once; the reports (timings aside) and the final
        // policy must be identical, bit for bit.
        let config = |threads| LoopConfig {
            iterations: 2,
            budget: Budget {
                max_line_searches: 8,
                ..Budget::default()
            },
            fresh_starts: 2,
            threads,
            ..LoopConfig::default()
        };
        let run = |threads| {
            let mut p = problem_with_fresh_policies();
            let mut evaluations = 0;
            let r = run_learning_loop(
                &mut p,
                &config(threads),
                &mut |pr| {
                    if pr.stage == Stage::Optimising {
                        evaluations = evaluations.max(pr.step);
                    }
                },
                &|| false,
            )
            .unwrap();
            (without_timings(r), p.policy.params(), evaluations)
        };
        let (serial, psi, evals) = run(1);
        assert!(evals > 0);
        for threads in [2, 3] {
            let (r, p, e) = run(threads);
            assert_eq!(r, serial, "threads = {threads}");
            assert_eq!(p, psi, "threads = {threads}");
            assert_eq!(e, evals, "threads = {threads}: progress");
        }
    }

    #[test]
    fn parallel_starts_stop_on_cancel() {
        let mut p = problem_with_fresh_policies();
        let config = LoopConfig {
            iterations: 1,
            fresh_starts: 3,
            threads: 2,
            ..LoopConfig::default()
        };
        let calls = std::cell::Cell::new(0u32);
        // Cancels once the policy search is under way.
        let cancel = || {
            calls.set(calls.get() + 1);
            calls.get() > 6
        };
        let r = run_learning_loop(&mut p, &config, &mut |_| {}, &cancel);
        assert!(matches!(r, Err(CoreError::Cancelled)), "{r:?}");
    }

    #[test]
    fn fresh_starts_need_a_sampler() {
        let mut p = problem();
        let config = LoopConfig {
            fresh_starts: 1,
            ..LoopConfig::default()
        };
        let r = run_learning_loop(&mut p, &config, &mut |_| {}, &|| false);
        assert!(matches!(r, Err(CoreError::InvalidSpec(m)) if m.contains("fresh")));
    }

    #[test]
    fn loop_stops_when_cancelled() {
        // Cancel during the first optimisation.
        let mut p = problem();
        let evaluations = Cell::new(0);
        let r = run_learning_loop(
            &mut p,
            &LoopConfig::default(),
            &mut |g| {
                if g.stage == Stage::Optimising {
                    evaluations.set(evaluations.get() + 1)
                }
            },
            &|| evaluations.get() > 3,
        );
        assert_eq!(r, Err(CoreError::Cancelled));
    }

    #[test]
    fn policy_optimisation_lowers_the_value() {
        // Reference: J at the start, recomputed independently after the
        // optimisation at the parameters the policy ends with.
        let dynamics = test_dynamics();
        let cost = test_cost();
        let x0 = test_x0();
        let mut ctrl = test_controller(None);
        let h = 20;
        let j0 = Propagator::new(&dynamics, &ctrl, Some(&cost))
            .unwrap()
            .value(&x0, h)
            .unwrap();
        let budget = Budget {
            max_line_searches: 20,
            ..Budget::default()
        };
        let r = optimize_policy(
            &dynamics,
            &mut ctrl,
            &cost,
            &x0,
            h,
            &budget,
            &mut |_, _| {},
            &|| false,
        )
        .unwrap();
        assert_eq!(r.initial_value, j0);
        let j1 = Propagator::new(&dynamics, &ctrl, Some(&cost))
            .unwrap()
            .value(&x0, h)
            .unwrap();
        assert!((j1 - r.value).abs() < 1e-12);
        assert!(j1 < j0 - 0.1, "J went from {j0} to {j1}");
        // Cancelled: the parameters are restored.
        let before = ctrl.params();
        let r = optimize_policy(
            &dynamics,
            &mut ctrl,
            &cost,
            &x0,
            h,
            &budget,
            &mut |_, _| {},
            &|| true,
        );
        assert_eq!(r, Err(CoreError::Cancelled));
        assert_eq!(ctrl.params(), before);
    }
}
