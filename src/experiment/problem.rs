//! The learning problem of an experiment: a built-in system as the
//! core's [`Plant`] ([`SimPlant`]), the model methods as its
//! [`ModelTrainer`] ([`MethodTrainer`]), and each system's policy and
//! learning cost as the system declares them ([`controller`],
//! [`learning_cost`]), put together by [`learning_problem`].

use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::ExperimentSpec;
use crate::core::CoreError;
use crate::core::augmented::{selection_moments, trig_inputs};
use crate::core::dynamics::{DynamicsModel, TrainOptions};
use crate::core::moments::saturate::SineSaturation;
use crate::core::moments::{Gaussian, ParametricBlock};
use crate::core::pilco::{
    Episode, LearningProblem, ModelTrainer, Plant, PlantState, PolicyFn, PolicySampler, RngState,
    TrainedModel,
};
use crate::core::policy::linear::LinearPolicy;
use crate::core::policy::rbf::RbfPolicy;
use crate::core::propagate::{BoxedPolicy, Controller};
use crate::core::relations::{Kappa, Method, ModelSpec, PositionVelocityPair, Relation};
use crate::sim::{self, PolicyClass, System, Variant};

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
