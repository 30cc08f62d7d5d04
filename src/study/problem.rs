//! The built-in systems as learning problems for the study: a simulated
//! plant (`crate::sim`) behind [`Plant`], the dynamics-model training of
//! `crate::core::dynamics` behind [`ModelTrainer`], a sine-saturated policy
//! and the system's learning cost.

use nalgebra::DVector;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{ProblemFactory, RunSpec};
use crate::core::CoreError;
use crate::core::data::Transitions;
use crate::core::dynamics::{DynamicsModel, TrainOptions};
use crate::core::moments::Gaussian;
use crate::core::pilco::{Episode, LearningProblem, ModelTrainer, Plant, PolicyFn, TrainedModel};
use crate::core::relations::{Method, ModelSpec, PositionVelocityPair};
use crate::core::moments::compose::Augment;
use crate::core::moments::saturate::SineSaturation;
use crate::core::moments::trig::{Harmonic, TrigFeatures, TrigPoly, TrigSeries};
use crate::core::policy::linear::LinearPolicy;
use crate::core::propagate::{BoxedBlock, BoxedPolicy, Controller};
use crate::sim::{self, System};

/// Builds every run from `crate::sim::by_name` (the paper's parameters).
pub struct BuiltinFactory;

/// A simulated system as the loop's plant, with its own seeded generator.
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
        // The simulator's policy cannot fail; remember the first error.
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
}

/// Trains `DynamicsModel`s of one specification.
pub struct SpecTrainer {
    pub spec: ModelSpec,
    pub options: TrainOptions,
}

impl ModelTrainer for SpecTrainer {
    fn train(
        &mut self,
        data: &Transitions,
        cancel: &dyn Fn() -> bool,
    ) -> Result<TrainedModel, CoreError> {
        let model =
            DynamicsModel::train_with_cancel(self.spec.clone(), data, &self.options, cancel)?;
        let sigma_kappa = model.kappa_var().iter().copied().collect();
        let nlml = model.metrics().output_nlml.clone();
        Ok(TrainedModel {
            method: self.spec.method.name().to_string(),
            hyperparameters: Vec::new(),
            sigma_kappa,
            nlml,
            dynamics: Box::new(model),
        })
    }
}

/// The model specification of a run on `system`.
pub fn model_spec(system: &dyn System, spec: &RunSpec) -> ModelSpec {
    ModelSpec {
        method: spec.method,
        state_dim: system.state_dim(),
        action_dim: system.action_dim(),
        dt: system.dt(),
        angles: system.angle_states(),
        pairs: system
            .position_velocity_pairs()
            .into_iter()
            .map(|(position, velocity)| PositionVelocityPair { position, velocity })
            .collect(),
        relation: None,
        kappa: if spec.method == Method::Standard {
            vec![]
        } else {
            vec![spec.sigma_kappa.kappa()]
        },
    }
}

impl ProblemFactory for BuiltinFactory {
    fn build(&self, spec: &RunSpec) -> Result<LearningProblem, CoreError> {
        let system = sim::by_name(&spec.settings.system, sim::Variant::Paper)?;
        let trainer = SpecTrainer {
            spec: model_spec(system.as_ref(), spec),
            options: TrainOptions {
                budget: spec.settings.train_budget.budget(),
            },
        };
        let (policy, cost) = policy_and_cost(system.as_ref(), spec.seed)?;
        Ok(LearningProblem {
            plant: Box::new(SimPlant::new(system, spec.seed)),
            trainer: Box::new(trainer),
            policy,
            cost,
        })
    }
}

/// The policy (x → bounded u) and learning cost (x → c) of a system.
///
/// Policy: a linear map of the policy input [x; sin θ_j, cos θ_j] (PILCO's
/// convention for angle states), seeded random start, through the sine
/// saturation to the action bounds (MATH.md §4). Cost: the pendulum's
/// (1 + cos θ)/2 (MATH.md §5).
pub fn policy_and_cost(
    system: &dyn System,
    seed: u64,
) -> Result<(BoxedPolicy, BoxedBlock), CoreError> {
    let d = system.state_dim();
    let u = system.action_dim();
    let angles = system.angle_states();
    let features: BoxedBlock = Box::new(Augment::whole(TrigFeatures::new(d, &angles)?));
    let f = features.output_dim();
    let linear = LinearPolicy::random(f, u, 0.1, seed)?;
    let bounds: Vec<f64> = system.action_bounds().iter().copied().collect();
    let squash: BoxedBlock = Box::new(SineSaturation::new(&bounds)?);
    let policy: BoxedPolicy = Box::new(Controller::new(
        d,
        Some(features),
        Box::new(linear),
        Some(squash),
    )?);
    let cost: BoxedBlock = match system.name() {
        "pendulum" | "pendulum-pilco" => {
            let theta = 1;
            Box::new(TrigPoly::new(
                d,
                vec![TrigSeries {
                    index: theta,
                    harmonics: vec![
                        Harmonic { n: 0.0, a: 0.0, b: 0.5 },
                        Harmonic { n: 1.0, a: 0.0, b: 0.5 },
                    ],
                }],
            )?)
        }
        other => {
            return Err(CoreError::InvalidSpec(format!(
                "the study has no learning cost for {other:?} yet"
            )));
        }
    };
    Ok((policy, cost))
}
