//! The unicycle case that `value` and `particles` share: PILCO's scenario
//! (10 states, 2 actions, the linear policy with bias, the scenario's loss,
//! H = 67), a dataset of random rollouts of 20 steps (seed 2; the unicycle
//! falls within a few) grown to at least `min_n` transitions, and models
//! trained on it with a short budget (20 line searches, 40 evaluations,
//! full GPs, one thread), so both benches time the same model.

#![allow(dead_code)]

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use pilcod::core::cost::Cost;
use pilcod::core::data::Transitions;
use pilcod::core::dynamics::{DynamicsModel, TrainOptions};
use pilcod::core::moments::Gaussian;
use pilcod::core::optimize::Budget;
use pilcod::core::propagate::Controller;
use pilcod::core::relations::{Kappa, Method, Relation};
use pilcod::experiment::{controller, learning_cost, model_spec};
use pilcod::sim::{self, System, Variant};

/// The scenario's horizon (PILCO: T = 10 s at Δt = 0.15 s).
pub const HORIZON: usize = 67;

/// The unicycle's data, loss, policy, initial state and horizon.
pub struct UnicycleCase {
    pub system: Box<dyn System>,
    pub data: Transitions,
    pub cost: Cost,
    pub policy: Controller,
    pub x0: Gaussian,
    pub horizon: usize,
}

impl UnicycleCase {
    /// The case on at least `min_n` transitions.
    pub fn new(min_n: usize) -> Self {
        let system = sim::by_name("unicycle", Variant::Paper).expect("the unicycle exists");
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut data = Transitions::empty(10, 2);
        while data.len() < min_n {
            let r = sim::random_rollout(system.as_ref(), 20, &mut rng).expect("a random rollout");
            data.extend(&r.transitions().expect("its transitions"))
                .expect("same sizes");
        }
        let cost = learning_cost(system.as_ref()).expect("the unicycle's loss");
        let policy = controller(system.as_ref(), None, 1).expect("the unicycle's policy");
        let x0 = Gaussian {
            mean: system.initial_mean(),
            cov: system.initial_covariance(),
        };
        Self {
            system,
            data,
            cost,
            policy,
            x0,
            horizon: HORIZON,
        }
    }

    /// A `method` model (Σ_κ learned, trapezoid relations) trained on the
    /// case's data.
    pub fn train(&self, method: Method) -> DynamicsModel {
        let spec = model_spec(
            self.system.as_ref(),
            method,
            Kappa::Learned,
            &Relation::Trapezoid,
        )
        .expect("a model spec");
        let opts = TrainOptions {
            budget: Budget {
                max_line_searches: 20,
                max_evaluations: 40,
                ..Budget::default()
            },
            sparse: None,
            threads: 1,
        };
        DynamicsModel::train(spec, &self.data, &opts).expect("training")
    }
}
