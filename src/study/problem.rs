//! The built-in systems as learning problems for the study: a simulated
//! plant (`crate::sim`) behind [`Plant`], the dynamics-model training of
//! `crate::core::dynamics` behind [`ModelTrainer`], a sine-saturated policy
//! and the system's learning cost.

use nalgebra::{DMatrix, DVector};

use super::{ProblemFactory, RunSpec};
use crate::core::CoreError;
use crate::core::cost::CostSpec;
use crate::core::data::Transitions;
use crate::core::dynamics::{DynamicsModel, TrainOptions};
use crate::core::moments::GaussianBlock;
use crate::core::moments::compose::{Augment, Chain};
use crate::core::moments::linear::LinearMap;
use crate::core::moments::saturate::SineSaturation;
use crate::core::moments::trig::TrigFeatures;
use crate::core::pilco::{LearningProblem, ModelTrainer, TrainedModel};
use crate::core::policy::linear::LinearPolicy;
use crate::core::policy::rbf::RbfPolicy;
use crate::core::propagate::{BoxedBlock, BoxedPolicy, Controller};
use crate::core::relations::{Method, ModelSpec, PositionVelocityPair};
use crate::experiment::SimPlant;
use crate::sim::{self, System};

/// Builds every run from `crate::sim::by_name` (the paper's parameters).
pub struct BuiltinFactory;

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

/// The RBF policy's centres (the paper's pendulum: 20).
pub const PENDULUM_RBF_CENTRES: usize = 20;

/// The policy (x → bounded u) and learning cost (x → c) of a system.
///
/// Pendulum (paper VI-A; PILCO `scenarios/pendulum/settings_pendulum.m`):
/// an RBF network of 20 centres on the policy input [θ̇, sin θ, cos θ],
/// centres drawn from that input's Gaussian at x_0, pseudo-targets
/// N(0, 0.1²), length-scales (1, 0.7, 0.7); the cost (1 + cos θ)/2
/// (MATH.md §5).
///
/// Unicycle (paper VI-B): a linear policy u = W x + b on the raw state
/// (seeded random W, std 0.01, b = 0); the learning cost is the saturating
/// cost (width 1) on the horizontal offset of the top of the unicycle from
/// the target, (r sin ψ − x_c, −(r_w + r) sin θ − y_c) with r_w = 0.22 m,
/// r = 0.81 m (SYSTEMS.md), i.e. the true cost's distance without its
/// second-order vertical term.
///
/// Every policy ends in the sine saturation to the action bounds (MATH.md §4).
pub fn policy_and_cost(
    system: &dyn System,
    seed: u64,
) -> Result<(BoxedPolicy, BoxedBlock), CoreError> {
    let d = system.state_dim();
    let u = system.action_dim();
    let bounds: Vec<f64> = system.action_bounds().iter().copied().collect();
    let squash: BoxedBlock = Box::new(SineSaturation::new(&bounds)?);
    match system.name() {
        "pendulum" | "pendulum-pilco" => {
            let (theta_dot, theta) = (0, 1);
            // [θ̇, θ, sin θ, cos θ] → [θ̇, sin θ, cos θ].
            let trig = Augment::whole(TrigFeatures::new(d, &[theta])?);
            let mut pick = DMatrix::zeros(3, d + 2);
            pick[(0, theta_dot)] = 1.0;
            pick[(1, d)] = 1.0;
            pick[(2, d + 1)] = 1.0;
            let features = Chain::new(trig, LinearMap::without_offset(pick)?)?;
            let x0 = sim::initial_gaussian(system);
            let z0 = features.moments(&x0.mean, &x0.cov)?;
            let cov = &z0.cov + DMatrix::identity(3, 3) * 1e-6;
            let ell = DVector::from_column_slice(&[1.0f64.ln(), 0.7f64.ln(), 0.7f64.ln()]);
            let rbf = RbfPolicy::random(PENDULUM_RBF_CENTRES, u, &z0.mean, &cov, &ell, 0.1, seed)?;
            let policy: BoxedPolicy = Box::new(Controller::new(
                d,
                Some(Box::new(features)),
                Box::new(rbf),
                Some(squash),
            )?);
            let cost: BoxedBlock = Box::new(CostSpec::Pendulum { angle: theta }.build(d)?);
            Ok((policy, cost))
        }
        "unicycle" => {
            use crate::sim::unicycle::{PITCH, ROLL, XC, YC};
            let linear = LinearPolicy::random(d, u, 0.01, seed)?;
            let policy: BoxedPolicy =
                Box::new(Controller::new(d, None, Box::new(linear), Some(squash))?);
            let (rw, r) = (0.22, 0.81);
            // g = [x; sin θ, cos θ, sin ψ, cos ψ].
            let mut map = DMatrix::zeros(2, d + 4);
            map[(0, XC)] = -1.0;
            map[(0, d + 2)] = r;
            map[(1, YC)] = -1.0;
            map[(1, d)] = -(rw + r);
            let cost: BoxedBlock = Box::new(
                CostSpec::Saturating {
                    target: DVector::zeros(d),
                    width: 1.0,
                    angles: vec![ROLL, PITCH],
                    map: Some(map),
                    weights: None,
                }
                .build(d)?,
            );
            Ok((policy, cost))
        }
        other => Err(CoreError::InvalidSpec(format!(
            "the study has no policy and learning cost for {other:?} yet"
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn learning_cost(cost: &BoxedBlock, x: &DVector<f64>) -> f64 {
        let d = x.len();
        cost.moments(x, &DMatrix::zeros(d, d)).unwrap().mean[0]
    }

    // Reference: the systems' own true costs (`sim`), written independently.
    // The pendulum's learning cost is the same function; the unicycle's drops
    // the second-order vertical term of the top's distance, so it agrees to
    // O(angle²) relative error for small tilts and is exactly 0 upright.
    #[test]
    fn learning_costs_match_the_true_costs() {
        let pendulum = sim::by_name("pendulum", sim::Variant::Paper).unwrap();
        let (policy, cost) = policy_and_cost(pendulum.as_ref(), 3).unwrap();
        assert_eq!((policy.input_dim(), policy.output_dim()), (2, 1));
        for th in [0.0, 0.5, 2.0, std::f64::consts::PI, -2.5] {
            let x = DVector::from_column_slice(&[0.3, th]);
            let (a, b) = (learning_cost(&cost, &x), pendulum.true_cost(&x));
            assert!((a - b).abs() < 1e-12, "θ = {th}: {a} vs {b}");
        }
        let unicycle = sim::by_name("unicycle", sim::Variant::Paper).unwrap();
        let (policy, cost) = policy_and_cost(unicycle.as_ref(), 3).unwrap();
        assert_eq!((policy.input_dim(), policy.output_dim()), (10, 2));
        let upright = DVector::zeros(10);
        assert!(learning_cost(&cost, &upright).abs() < 1e-12);
        use crate::sim::unicycle::{PITCH, ROLL, XC, YC};
        for (i, v) in [(ROLL, 0.05), (PITCH, -0.05), (XC, 0.3), (YC, -0.2)] {
            let mut x = DVector::zeros(10);
            x[i] = v;
            let (a, b) = (learning_cost(&cost, &x), unicycle.true_cost(&x));
            assert!(b > 1e-4, "the true cost must see the offset");
            assert!((a - b).abs() < 0.02 * b, "state {i} = {v}: {a} vs {b}");
        }
    }
}
