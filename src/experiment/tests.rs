//! Tests of the experiment layer: each system's problem (cost, policy,
//! GP input) against its reference, and whole runs.

use super::*;
use crate::core::dynamics::{DynamicsModel, TrainOptions};
use crate::core::moments::GaussianBlock;
use crate::core::moments::ParametricBlock;
use crate::core::optimize::Budget;
use crate::core::relations::{Kappa, Method, Relation};
use crate::sim::{self, PolicyClass, Variant};
use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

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
    assert_eq!(
        policy_class(cartpole.as_ref(), Some(7)).kind().as_str(),
        "rbf"
    );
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
        let structure = |name: &str| {
            let system = sim::by_name(name, Variant::Paper).unwrap();
            model_spec(
                system.as_ref(),
                method,
                Kappa::Variance(1e-8),
                &Relation::Trapezoid,
            )
            .unwrap()
            .validate()
            .unwrap()
        };
        let st = structure("unicycle");
        let dyni = [1, 2, 3, 4, 5, 6, 7, 8, 10].map(|k: usize| PILCO_STATE_ORDER[k - 1]);
        let mut want: Vec<Source> = dyni.iter().map(|&i| Source::State(i)).collect();
        want.sort_by_key(|s| match s {
            Source::State(i) => *i,
            _ => usize::MAX,
        });
        want.extend([Source::Action(0), Source::Action(1)]);
        assert_eq!(st.gp_inputs, want, "{method:?}");
        assert!(!st.gp_inputs.contains(&Source::State(YAW)));
        assert_eq!(structure("unicycle-offset").gp_input_dim(), 12);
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
            crate::core::pilco::run_learning_loop(&mut problem, &config, &mut |_| {}, &|| false)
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
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("r.json")).unwrap()).unwrap();
    assert_eq!(json["iterations"].as_array().unwrap().len(), 2);
    let svg = std::fs::read_to_string(dir.path().join("p.svg")).unwrap();
    assert!(svg.contains("<svg") && svg.contains("cost-to-go"));
}
