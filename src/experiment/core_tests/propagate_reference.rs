//! The fast propagation against the independent plain reference of
//! `reference.rs`, step by step (issue 17), on the pendulum (trained
//! standard, integral and derivative models of `model_tests`), the
//! cart-pole and the unicycle (standard and integral models at fixed
//! hyperparameters on simulated random-rollout data), with the systems'
//! controllers and learning costs as the experiment builds them.
//!
//! References and tolerances:
//! - J over H = 100 from the reference: relative difference ≤ 1e-6.
//! - every step's mean and covariance: within the computation's own
//!   round-off floor, measured here as the change of the fast trajectory
//!   when x_0's covariance is scaled by 1 ± 1e-9 (a perturbation that moves
//!   a smooth computation by ~1e-9 relative: anything above that is
//!   round-off). The tolerance is 10 × the largest floor of the steps so
//!   far plus 1e-9. The reference computes the GP variances in its centred
//!   form (`RefGp::stable_cov`), whose own floor is ~1e-4 of the plain
//!   sums', so what is compared is the fast path's round-off.
//! - the test can see the issue: the reference with the features
//!   re-derived from a Gaussian (x, u) ([`Features::Rederived`], the
//!   propagation before issue 17) differs from the fast path by far more
//!   than that tolerance on the systems with angles.
//!
//! Plus one Monte Carlo step that samples the *states* (state → features →
//! policy → GP → next state), against the moment-matched step.

use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::propagate_model;
use crate::core::augmented::Source;
use crate::core::cost::Cost;
use crate::core::data::Transitions;
use crate::core::dynamics::DynamicsModel;
use crate::core::gp::SeArdHyper;
use crate::core::moments::{Gaussian, GaussianBlock, ParametricBlock};
use crate::core::propagate::reference::{
    Features, RefController, RefDynamics, RefGp, RefPolicy, RefProblem,
};
use crate::core::propagate::*;
use crate::core::relations::{Method, ModelSpec, PositionVelocityPair};
use crate::sim::{self, System, Variant};

const HORIZON: usize = 100;

fn eval(s: Source, x: &[f64], u: &[f64]) -> f64 {
    match s {
        Source::State(i) => x[i],
        Source::Sin(i) => x[i].sin(),
        Source::Cos(i) => x[i].cos(),
        Source::Action(j) => u[j],
    }
}

/// The reference model from the data the fast model was conditioned on.
fn ref_dynamics(model: &DynamicsModel, data: &Transitions) -> RefDynamics {
    let st = model.structure();
    let n = data.len();
    let a = st.gp_inputs.len();
    let mut z = DMatrix::zeros(n, a);
    for i in 0..n {
        let x: Vec<f64> = data.states.row(i).iter().copied().collect();
        let u: Vec<f64> = data.actions.row(i).iter().copied().collect();
        for (k, &s) in st.gp_inputs.iter().enumerate() {
            z[(i, k)] = eval(s, &x, &u);
        }
    }
    let dx = &data.next_states - &data.states;
    let y = DMatrix::from_fn(n, st.modelled.len(), |i, e| dx[(i, st.modelled[e])]);
    let hypers = model
        .gp()
        .outputs
        .iter()
        .map(|o| {
            (
                o.hyper.log_lengthscales.iter().copied().collect(),
                o.hyper.log_signal_std,
                o.hyper.log_noise_std,
            )
        })
        .collect::<Vec<_>>();
    assert_eq!(
        model.metrics().max_jitter,
        0.0,
        "the reference adds no jitter"
    );
    RefDynamics {
        gp_inputs: st.gp_inputs.clone(),
        gp: RefGp::regression(&z, &y, &hypers),
        modelled: st.modelled.clone(),
        reconstructed: st.reconstructed.clone(),
        m: st.m.clone(),
        kappa_var: model.kappa_var().iter().copied().collect(),
    }
}

/// The reference controller from the fast one's inputs and parameters
/// (`rbf`: RbfPolicy's layout; `linear`: LinearPolicy's).
fn ref_controller(ctrl: &Controller, rbf: bool, u_max: &[f64]) -> RefController {
    let p = ctrl.params();
    let f = ctrl.inputs().len();
    let u = ctrl.output_dim();
    let policy = if rbf {
        let n = (p.len() - f * u) / (f + u);
        let c = DMatrix::from_column_slice(n, f, &p.as_slice()[..n * f]);
        let t = DMatrix::from_column_slice(n, u, &p.as_slice()[n * f..n * f + n * u]);
        let l = DMatrix::from_column_slice(f, u, &p.as_slice()[n * f + n * u..]);
        RefPolicy::Rbf(RefGp::rbf_policy(&c, &t, &l))
    } else {
        RefPolicy::Linear {
            w: DMatrix::from_column_slice(u, f, &p.as_slice()[..u * f]),
            b: DVector::from_column_slice(&p.as_slice()[u * f..]),
        }
    };
    RefController {
        inputs: ctrl.inputs().to_vec(),
        policy,
        u_max: Some(u_max.to_vec()),
    }
}

/// Largest entry-wise difference of two means relative to their scale
/// (the larger of the largest |mean| and the largest standard deviation),
/// and of two covariances relative to the largest |entry|.
fn rel_gaps(a: &Gaussian, b_mean: &DVector<f64>, b_cov: &DMatrix<f64>) -> (f64, f64) {
    let sd = (0..b_cov.nrows())
        .map(|i| b_cov[(i, i)].max(0.0).sqrt())
        .fold(0.0, f64::max);
    let ms = b_mean.amax().max(sd);
    (
        (&a.mean - b_mean).amax() / ms,
        (&a.cov - b_cov).amax() / b_cov.amax(),
    )
}

/// What one comparison found.
struct Agreement {
    j_fast: f64,
    j_ref: f64,
    j_rederived: f64,
    /// Largest per-step gaps (mean, covariance) to the reference, to the
    /// re-derived reference, and the largest floor.
    worst: (f64, f64),
    worst_rederived: (f64, f64),
    floor: (f64, f64),
}

/// Runs the fast path, the reference (both feature variants) and the
/// floor measurement over H steps; prints a per-step table; asserts the
/// tolerances of the module doc.
#[allow(clippy::too_many_arguments)]
fn compare(
    what: &str,
    model: &DynamicsModel,
    data: &Transitions,
    ctrl: &Controller,
    rbf: bool,
    u_max: &[f64],
    cost: &Cost,
    x0: &Gaussian,
) -> Agreement {
    let d = x0.mean.len();
    let prop = Propagator::new(model, ctrl, Some(cost)).unwrap();
    let fast = prop.trajectory(x0, HORIZON).unwrap();
    let vg = prop.value_and_gradient(x0, HORIZON).unwrap();
    let fast_b: Vec<Trajectory> = [1.0 + 1e-9, 1.0 - 1e-9]
        .iter()
        .map(|f| {
            let x = Gaussian {
                mean: x0.mean.clone(),
                cov: &x0.cov * *f,
            };
            prop.trajectory(&x, HORIZON).unwrap()
        })
        .collect();
    let mut problem = RefProblem {
        d,
        u: ctrl.output_dim(),
        controller: ref_controller(ctrl, rbf, u_max),
        dynamics: ref_dynamics(model, data),
        cost: cost.spec().clone(),
        features: Features::Chained,
    };
    // The centred variances: the reference's own floor is then 1e-4 of the
    // plain form's (bench_problem_floor_and_value), so the gaps below are the
    // fast path's.
    problem.dynamics.gp.stable = true;
    let (steps, costs) = problem.trajectory(&x0.mean, &x0.cov, HORIZON);
    problem.dynamics.gp.stable = false;
    problem.features = Features::Rederived;
    let (steps_r, costs_r) = problem.trajectory(&x0.mean, &x0.cov, HORIZON);
    let j_ref: f64 = costs.iter().skip(1).sum();
    let j_rederived: f64 = costs_r.iter().skip(1).sum();
    let j_fast = fast.cost_to_go();
    println!("{what}: J fast {j_fast:.10}, reference {j_ref:.10}, re-derived {j_rederived:.10}");
    println!("{what}:  t  | mean gap  cov gap  | floor mean floor cov | re-derived mean cov");
    let mut floor_so_far: (f64, f64) = (0.0, 0.0);
    let mut out = Agreement {
        j_fast,
        j_ref,
        j_rederived,
        worst: (0.0, 0.0),
        worst_rederived: (0.0, 0.0),
        floor: (0.0, 0.0),
    };
    let mut failures = Vec::new();
    for t in 1..=HORIZON {
        let f = &fast.states[t];
        let (gm, gc) = rel_gaps(f, &steps[t - 1].mean, &steps[t - 1].cov);
        let (rm, rc) = rel_gaps(f, &steps_r[t - 1].mean, &steps_r[t - 1].cov);
        let (fm, fc) = fast_b
            .iter()
            .map(|b| rel_gaps(&b.states[t], &f.mean, &f.cov))
            .fold((0.0f64, 0.0f64), |a, g| (a.0.max(g.0), a.1.max(g.1)));
        floor_so_far = (floor_so_far.0.max(fm), floor_so_far.1.max(fc));
        out.worst = (out.worst.0.max(gm), out.worst.1.max(gc));
        out.worst_rederived = (out.worst_rederived.0.max(rm), out.worst_rederived.1.max(rc));
        if t <= 5 || t % 10 == 0 {
            println!(
                "{what}: {t:3} | {gm:8.1e} {gc:8.1e} | {fm:8.1e} {fc:8.1e} | {rm:8.1e} {rc:8.1e}"
            );
        }
        let (tm, tc) = (10.0 * floor_so_far.0 + 1e-9, 10.0 * floor_so_far.1 + 1e-9);
        if gm > tm || gc > tc {
            failures.push(format!("t = {t}: gaps {gm:e}, {gc:e} above {tm:e}, {tc:e}"));
        }
        // The action's moments agree as well.
        let a = &fast.actions[t - 1];
        let (am, ac) = (
            (&a.mean - &steps[t - 1].action_mean).amax(),
            (&a.cov - &steps[t - 1].action_cov).amax(),
        );
        assert!(
            am <= 1e-6 * (1.0 + a.mean.amax()) && ac <= 1e-6 * (1e-6 + a.cov.amax()),
            "{what} t = {t}: action gaps {am:e} {ac:e}"
        );
    }
    out.floor = floor_so_far;
    let j_rel = (j_fast - j_ref).abs() / j_ref.abs();
    println!(
        "{what}: |ΔJ|/J = {j_rel:.1e} (re-derived {:.1e}); worst gaps {:.1e} {:.1e}, \
         re-derived {:.1e} {:.1e}, floor {:.1e} {:.1e}",
        (j_fast - j_rederived).abs() / j_ref.abs(),
        out.worst.0,
        out.worst.1,
        out.worst_rederived.0,
        out.worst_rederived.1,
        out.floor.0,
        out.floor.1
    );
    assert!(j_rel <= 1e-6, "{what}: J {j_fast} vs reference {j_ref}");
    assert!((vg.value - j_fast).abs() <= 1e-10 * j_fast.abs(), "{what}");
    assert!(failures.is_empty(), "{what}:\n{}", failures.join("\n"));
    out
}

/// The cost of the per-step check is the reference's; keep the runs few.
fn pendulum_case(method: Method) -> Agreement {
    let model = propagate_model::trained(method);
    let data = propagate_model::training_data();
    let ctrl = propagate_model::controller(&propagate_model::policy_params(17, 1.0));
    let cost = propagate_model::cost();
    compare(
        &format!("pendulum {}", method.name()),
        model,
        &data,
        &ctrl,
        true,
        &[3.0],
        &cost,
        &propagate_model::x0(),
    )
}

// Reference: reference.rs (module doc above), trained pendulum models.
#[test]
fn pendulum_propagation_agrees_with_the_reference_at_every_step() {
    for method in [Method::Standard, Method::Integral, Method::Derivative] {
        let a = pendulum_case(method);
        // The old approximation is visible: far outside the tolerance.
        assert!(
            a.worst_rederived.0 > 100.0 * (a.worst.0 + a.floor.0 + 1e-9)
                || a.worst_rederived.1 > 100.0 * (a.worst.1 + a.floor.1 + 1e-9),
            "{method:?}: the re-derived reference is not distinguishable"
        );
        assert!((a.j_ref - a.j_rederived).abs() > 1e-7 * a.j_ref);
        assert!(a.j_fast > 0.0);
    }
}

/// `rollouts` random rollouts of `steps` transitions of a system.
fn system_data(system: &dyn System, rollouts: usize, steps: usize, seed: u64) -> Transitions {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    let mut all = Transitions::empty(system.state_dim(), system.action_dim());
    for _ in 0..rollouts {
        let ro = sim::random_rollout(system, steps, &mut r).unwrap();
        all.extend(&ro.transitions().unwrap()).unwrap();
    }
    all
}

/// A model of `method` at fixed hyperparameters on `data`: ℓ_d = 2 × the
/// spread of GP input d, α = 2 × the spread of the target, σ_ε = α/50;
/// Σ_κ = 1e-6 per reconstructed state.
fn fixed_model(system: &dyn System, method: Method, data: &Transitions) -> DynamicsModel {
    let (d, u) = (system.state_dim(), system.action_dim());
    let angles = system.angle_states();
    let spec = match method {
        Method::Standard => ModelSpec::standard(d, u, system.dt(), angles),
        m => {
            let pairs = system
                .position_velocity_pairs()
                .into_iter()
                .map(|(position, velocity)| PositionVelocityPair { position, velocity })
                .collect();
            ModelSpec::with_pairs(m, d, u, system.dt(), angles, pairs)
        }
    };
    let st = spec.validate().unwrap();
    let z = crate::core::dynamics::model::gp_inputs(&st, data);
    let y = crate::core::dynamics::model::modelled_targets(&st, data);
    let spread = |c: DVector<f64>| {
        let m = c.mean();
        (c.map(|v| (v - m) * (v - m)).mean()).sqrt().max(1e-3)
    };
    let ell: Vec<f64> = (0..z.ncols())
        .map(|k| (2.0 * spread(z.column(k).into_owned())).ln())
        .collect();
    let hypers: Vec<SeArdHyper> = (0..y.ncols())
        .map(|e| {
            let sf = 2.0 * spread(y.column(e).into_owned());
            let mut v = ell.clone();
            v.extend([sf.ln(), (sf / 50.0).ln()]);
            SeArdHyper::from_slice(&v)
        })
        .collect();
    let kv = vec![1e-6; st.n_reconstructed()];
    DynamicsModel::from_hyperparameters(spec, data, &hypers, &kv).unwrap()
}

// Reference: reference.rs, the cart-pole (angle features in the policy and
// the GP input, 10-centre RBF policy with pseudo-targets scaled so the
// actions reach the saturation, the pole-tip cost), standard and integral.
#[test]
fn cartpole_propagation_agrees_with_the_reference_at_every_step() {
    let system = sim::by_name("cartpole", Variant::Paper).unwrap();
    let data = system_data(system.as_ref(), 3, 30, 5);
    let mut ctrl = crate::experiment::controller(system.as_ref(), None, 2).unwrap();
    let mut p = ctrl.params();
    let (f, n) = (ctrl.inputs().len(), 10);
    for i in n * f..n * f + n {
        p[i] *= 30.0;
    }
    ctrl.set_params(&p).unwrap();
    let cost = crate::experiment::learning_cost(system.as_ref()).unwrap();
    let x0 = Gaussian {
        mean: system.initial_mean(),
        cov: system.initial_covariance() * 4.0,
    };
    let bounds: Vec<f64> = system.action_bounds().iter().copied().collect();
    for method in [Method::Standard, Method::Integral] {
        let model = fixed_model(system.as_ref(), method, &data);
        let a = compare(
            &format!("cartpole {}", method.name()),
            &model,
            &data,
            &ctrl,
            true,
            &bounds,
            &cost,
            &x0,
        );
        assert!(a.worst_rederived.1 > 100.0 * (a.worst.1 + a.floor.1 + 1e-9));
    }
}

// Reference: reference.rs, the unicycle (no angle states in the model or
// the policy: the linear policy on the raw state; the saturating cost reads
// two angles through sin/cos), standard and integral. Without features the
// two variants coincide: this checks the rest of the chain (reconstruction
// of three pairs, two actions, the cost's own features).
#[test]
fn unicycle_propagation_agrees_with_the_reference_at_every_step() {
    let system = sim::by_name("unicycle", Variant::Paper).unwrap();
    let data = system_data(system.as_ref(), 2, 20, 8);
    let mut ctrl = crate::experiment::controller(system.as_ref(), None, 3).unwrap();
    let mut r = ChaCha8Rng::seed_from_u64(4);
    let p = DVector::from_fn(ctrl.n_params(), |_, _| {
        0.3 * r.sample::<f64, _>(StandardNormal)
    });
    ctrl.set_params(&p).unwrap();
    let cost = crate::experiment::learning_cost(system.as_ref()).unwrap();
    let x0 = Gaussian {
        mean: system.initial_mean(),
        cov: system.initial_covariance(),
    };
    let bounds: Vec<f64> = system.action_bounds().iter().copied().collect();
    for method in [Method::Standard, Method::Integral] {
        let model = fixed_model(system.as_ref(), method, &data);
        compare(
            &format!("unicycle {}", method.name()),
            &model,
            &data,
            &ctrl,
            false,
            &bounds,
            &cost,
            &x0,
        );
    }
}

// Reference: 4·10⁵ Monte Carlo samples of one whole step through the
// trained standard pendulum model: x ~ N(μ_0, Σ_0) sampled, then the true
// features sin θ, cos θ of each sample, the deterministic policy on them,
// the GP's posterior (mean + posterior std × N(0, 1)) at the true GP input,
// x_{t+1} = x + Δ. Moment matching treats [x; t; u] as jointly Gaussian
// where it is not, so the agreement is approximate; stated tolerance per
// entry: 5 standard errors plus 2 % (means: of the state's std; covariances:
// of the largest entry). Printed: the gaps, and the gaps of the
// re-derived variant, which is no closer.
#[test]
fn one_step_matches_monte_carlo_through_the_sampled_states() {
    let model = propagate_model::trained(Method::Standard);
    let ctrl = propagate_model::controller(&propagate_model::policy_params(17, 1.0));
    let x0 = propagate_model::x0();
    let prop = Propagator::new(model, &ctrl, None).unwrap();
    let step = prop.step(&x0).unwrap();
    let st = model.structure();
    let n = 400_000;
    let mut r = ChaCha8Rng::seed_from_u64(91);
    let l0 = x0.cov.clone().cholesky().unwrap().l();
    let mut zs = DMatrix::zeros(n, st.gp_input_dim());
    let mut xs = Vec::with_capacity(n);
    let mut us = Vec::with_capacity(n);
    for i in 0..n {
        let e = DVector::from_fn(2, |_, _| r.sample::<f64, _>(StandardNormal));
        let x = &x0.mean + &l0 * e;
        let u = ctrl.act(&x).unwrap();
        let z = st.gp_input(x.as_slice(), u.as_slice());
        zs.row_mut(i).copy_from_slice(&z);
        xs.push(x);
        us.push(u[0]);
    }
    let (mean, var) = model.gp().predict(&zs).unwrap();
    let mut next = Vec::with_capacity(n);
    for (i, x) in xs.iter().enumerate() {
        let mut y = x.clone();
        for (e, &s) in st.modelled.iter().enumerate() {
            y[s] += mean[(i, e)] + var[(i, e)].sqrt() * r.sample::<f64, _>(StandardNormal);
        }
        next.push(y);
    }
    let mc_mean = next.iter().fold(DVector::zeros(2), |a, x| a + x) / n as f64;
    let dev: Vec<DVector<f64>> = next.iter().map(|x| x - &mc_mean).collect();
    let mc_cov = dev
        .iter()
        .fold(DMatrix::zeros(2, 2), |a, v| a + v * v.transpose())
        / n as f64;
    // Standard errors of the mean and covariance entries.
    let se_cov = DMatrix::from_fn(2, 2, |i, j| {
        let m4 = dev
            .iter()
            .map(|v| (v[i] * v[j] - mc_cov[(i, j)]).powi(2))
            .sum::<f64>()
            / n as f64;
        (m4 / n as f64).sqrt()
    });
    let u_mean = us.iter().sum::<f64>() / n as f64;
    let u_var = us.iter().map(|u| (u - u_mean).powi(2)).sum::<f64>() / n as f64;
    println!(
        "Monte Carlo step: mean {} (moment matching {}), cov {} (moment matching {}); \
         action mean {u_mean:.5} var {u_var:.5} (moment matching {:.5} {:.5})",
        mc_mean,
        step.next.mean,
        mc_cov,
        step.next.cov,
        step.action.mean[0],
        step.action.cov[(0, 0)]
    );
    for i in 0..2 {
        let sd = mc_cov[(i, i)].sqrt();
        let gap = (step.next.mean[i] - mc_mean[i]).abs();
        println!(
            "mean {i}: gap {:.2} std ({:.1} se)",
            gap / sd,
            gap / (sd / (n as f64).sqrt())
        );
        assert!(gap <= 5.0 * sd / (n as f64).sqrt() + 0.02 * sd, "mean {i}");
        for j in 0..2 {
            let gap = (step.next.cov[(i, j)] - mc_cov[(i, j)]).abs();
            println!(
                "cov {i}{j}: gap {:.2e} = {:.2} % of the largest entry ({:.1} se)",
                gap,
                100.0 * gap / mc_cov.amax(),
                gap / se_cov[(i, j)]
            );
            assert!(
                gap <= 5.0 * se_cov[(i, j)] + 0.02 * mc_cov.amax(),
                "cov {i}{j}"
            );
        }
    }
}

/// Writes a matrix as CSV (full precision) for the external comparison.
fn write_csv(dir: &std::path::Path, name: &str, m: &DMatrix<f64>) {
    let mut s = String::new();
    for i in 0..m.nrows() {
        let row: Vec<String> = (0..m.ncols())
            .map(|j| format!("{:.17e}", m[(i, j)]))
            .collect();
        s.push_str(&row.join(","));
        s.push('\n');
    }
    std::fs::write(dir.join(name), s).unwrap();
}

// The problem of benches/value.rs (pendulum, n = 300 full GP trained with
// 30 line searches, the 20-centre RBF policy of seed 1, x_0 from the
// system, cost (1 + cos θ)/2, H = 100): J and dJ/dψ at H = 1, 40, 100, the
// round-off floor per step (x_0's covariance scaled by 1 ± 1e-9), the
// agreement with the reference, and the terms of the GP output variances
// with their cancellation. With PILCOD_EXPORT=<dir> it also writes the
// problem as CSV files for an external run of PILCO's own code. Slow (the
// reference on n = 300): run by name,
// `cargo test --release --lib bench_problem -- --ignored --nocapture`.
#[test]
#[ignore]
fn bench_problem_floor_and_value() {
    use crate::core::dynamics::TrainOptions;
    use crate::core::optimize::Budget;
    let system = sim::by_name("pendulum", Variant::Paper).unwrap();
    let data = system_data(system.as_ref(), 3, 100, 1);
    let spec = ModelSpec::standard(2, 1, system.dt(), system.angle_states());
    let opts = TrainOptions {
        budget: Budget {
            max_line_searches: 30,
            max_evaluations: 60,
            ..Budget::default()
        },
        sparse: None,
        ..TrainOptions::default()
    };
    let model = DynamicsModel::train(spec, &data, &opts).unwrap();
    let ctrl = crate::experiment::controller(system.as_ref(), None, 1).unwrap();
    let cost = crate::experiment::learning_cost(system.as_ref()).unwrap();
    let x0 = Gaussian {
        mean: system.initial_mean(),
        cov: system.initial_covariance(),
    };
    for o in &model.gp().outputs {
        println!(
            "GP output: log ℓ {:?}, α {:.3}, σ_ε {:.2e}",
            o.hyper.log_lengthscales.as_slice(),
            o.hyper.log_signal_std.exp(),
            o.hyper.log_noise_std.exp()
        );
    }
    let prop = Propagator::new(&model, &ctrl, Some(&cost)).unwrap();
    let mut results = Vec::new();
    for h in [1, 40, 100] {
        let vg = prop.value_and_gradient(&x0, h).unwrap();
        println!(
            "H = {h}: J = {:.12}, |dJ/dψ| = {:.10}",
            vg.value,
            vg.gradient.norm()
        );
        results.push((h, vg));
    }
    let fast = prop.trajectory(&x0, HORIZON).unwrap();
    let bumped: Vec<Trajectory> = [1.0 + 1e-9, 1.0 - 1e-9]
        .iter()
        .map(|f| {
            prop.trajectory(
                &Gaussian {
                    mean: x0.mean.clone(),
                    cov: &x0.cov * *f,
                },
                HORIZON,
            )
            .unwrap()
        })
        .collect();
    let problem = RefProblem {
        d: 2,
        u: 1,
        controller: ref_controller(&ctrl, true, &[3.0]),
        dynamics: ref_dynamics(&model, &data),
        cost: cost.spec().clone(),
        features: Features::Chained,
    };
    let (steps, costs) = problem.trajectory(&x0.mean, &x0.cov, HORIZON);
    let j_ref: f64 = costs.iter().skip(1).sum();
    println!(
        "reference J(100) = {j_ref:.12}, |ΔJ|/J = {:.1e}",
        (fast.cost_to_go() - j_ref).abs() / j_ref
    );
    println!(" t  | floor mean floor cov | ref gap mean cov");
    for t in 1..=HORIZON {
        let f = &fast.states[t];
        let floor = bumped
            .iter()
            .map(|b| rel_gaps(&b.states[t], &f.mean, &f.cov))
            .fold((0.0f64, 0.0f64), |a, g| (a.0.max(g.0), a.1.max(g.1)));
        let gap = rel_gaps(f, &steps[t - 1].mean, &steps[t - 1].cov);
        if t <= 5 || t % 10 == 0 {
            println!(
                "{t:3} | {:8.1e} {:8.1e} | {:8.1e} {:8.1e}",
                floor.0, floor.1, gap.0, gap.1
            );
        }
    }
    // The approximation before issue 17, on this problem.
    let mut rederived = problem.clone();
    rederived.features = Features::Rederived;
    let (_, costs_r) = rederived.trajectory(&x0.mean, &x0.cov, HORIZON);
    for h in [1, 40, 100] {
        let jf: f64 = fast.cost_mean.iter().skip(1).take(h).sum();
        let jp: f64 = costs.iter().skip(1).take(h).sum();
        let jr: f64 = costs_r.iter().skip(1).take(h).sum();
        println!(
            "H = {h}: J fast {jf:.9}, reference {jp:.9} ({:.1e}), re-derived features \
             {jr:.9} ({:.1e})",
            (jf - jp).abs() / jp,
            (jr - jp).abs() / jp
        );
    }
    // The reference's own floor, in its plain form and in the centred form
    // of RefGp::stable_cov.
    let mut stable = problem.clone();
    stable.dynamics.gp.stable = true;
    let (steps_s, costs_s) = stable.trajectory(&x0.mean, &x0.cov, HORIZON);
    let j_s: f64 = costs_s.iter().skip(1).sum();
    println!(
        "stable reference J(100) = {j_s:.12}; |ΔJ|/J to fast {:.1e}, to plain reference {:.1e}",
        (fast.cost_to_go() - j_s).abs() / j_s,
        (j_ref - j_s).abs() / j_s
    );
    let floor_of = |p: &RefProblem, base: &[crate::core::propagate::reference::RefStep]| {
        let bumped: Vec<_> = [1.0 + 1e-9, 1.0 - 1e-9]
            .iter()
            .map(|f| p.trajectory(&x0.mean, &(&x0.cov * *f), HORIZON).0)
            .collect();
        (1..=HORIZON)
            .map(|t| {
                let b = &base[t - 1];
                bumped
                    .iter()
                    .map(|tr| {
                        let g = Gaussian {
                            mean: tr[t - 1].mean.clone(),
                            cov: tr[t - 1].cov.clone(),
                        };
                        rel_gaps(&g, &b.mean, &b.cov)
                    })
                    .fold((0.0f64, 0.0f64), |a, g| (a.0.max(g.0), a.1.max(g.1)))
            })
            .collect::<Vec<_>>()
    };
    let floor_plain = floor_of(&problem, &steps);
    let floor_stable = floor_of(&stable, &steps_s);
    println!(" t  | plain ref floor | stable ref floor | fast − stable ref");
    for t in 1..=HORIZON {
        if t <= 5 || t % 10 == 0 {
            let g = rel_gaps(&fast.states[t], &steps_s[t - 1].mean, &steps_s[t - 1].cov);
            println!(
                "{t:3} | {:8.1e} {:8.1e} | {:8.1e} {:8.1e} | {:8.1e} {:8.1e}",
                floor_plain[t - 1].0,
                floor_plain[t - 1].1,
                floor_stable[t - 1].0,
                floor_stable[t - 1].1,
                g.0,
                g.1
            );
        }
    }
    for t in [1, 40] {
        let (zm, zs) = &steps[t - 1].gp_input;
        for (o, v) in problem
            .dynamics
            .gp
            .variance_terms(zm, zs)
            .iter()
            .enumerate()
        {
            println!(
                "step {t} output {o}: S = {:.3e}; βᵀQβ {:.6e} (Σ|·| {:.2e}), M² {:.6e}, \
                 α² {:.6e}, tr(K⁻¹Q) {:.6e} (Σ|·| {:.2e}): amplification βQβ {:.1e}, \
                 tr {:.1e}",
                v.variance,
                v.beta_q_beta,
                v.beta_q_beta_abs,
                v.mean_sq,
                v.alpha2,
                v.trace_kinv_q,
                v.trace_kinv_q_abs,
                v.beta_q_beta_abs / v.variance,
                v.trace_kinv_q_abs / v.variance
            );
        }
    }
    if let Ok(dir) = std::env::var("PILCOD_EXPORT") {
        let dir = std::path::Path::new(&dir);
        std::fs::create_dir_all(dir).unwrap();
        let st = model.structure();
        let z = crate::core::dynamics::model::gp_inputs(st, &data);
        write_csv(dir, "inputs.csv", &z);
        write_csv(dir, "targets.csv", &(&data.next_states - &data.states));
        let hyp = DMatrix::from_fn(z.ncols() + 2, 2, |i, e| {
            model.gp().outputs[e].hyper.to_vec()[i]
        });
        write_csv(dir, "hyp.csv", &hyp);
        let p = ctrl.params();
        let (f, n) = (3, 20);
        write_csv(
            dir,
            "centres.csv",
            &DMatrix::from_column_slice(n, f, &p.as_slice()[..n * f]),
        );
        write_csv(
            dir,
            "pseudo_targets.csv",
            &DMatrix::from_column_slice(n, 1, &p.as_slice()[n * f..n * f + n]),
        );
        write_csv(
            dir,
            "policy_log_ell.csv",
            &DMatrix::from_column_slice(f, 1, &p.as_slice()[n * f + n..]),
        );
        write_csv(
            dir,
            "x0_mean.csv",
            &DMatrix::from_column_slice(2, 1, x0.mean.as_slice()),
        );
        write_csv(dir, "x0_cov.csv", &x0.cov);
        for (h, vg) in &results {
            write_csv(
                dir,
                &format!("pilcod_J_H{h}.csv"),
                &DMatrix::from_element(1, 1, vg.value),
            );
            write_csv(
                dir,
                &format!("pilcod_dJ_H{h}.csv"),
                &DMatrix::from_column_slice(vg.gradient.len(), 1, vg.gradient.as_slice()),
            );
        }
        let traj = DMatrix::from_fn(HORIZON + 1, 6, |t, c| match c {
            0 | 1 => fast.states[t].mean[c],
            2 => fast.states[t].cov[(0, 0)],
            3 => fast.states[t].cov[(0, 1)],
            4 => fast.states[t].cov[(1, 1)],
            _ => fast.cost_mean[t],
        });
        write_csv(dir, "pilcod_trajectory.csv", &traj);
        println!("exported to {}", dir.display());
    }
}

// Reference: the plain double sums of RefGp::moments. The centred form
// (RefGp::stable_cov) is algebraically the same S; on a well-conditioned
// GP (no cancellation to speak of) the two agree to 1e-10 relative, at a
// small and a large input variance.
#[test]
fn centred_reference_variances_equal_the_plain_ones() {
    let mut r = ChaCha8Rng::seed_from_u64(12);
    let (n, a) = (30, 3);
    let z = DMatrix::from_fn(n, a, |_, _| r.random_range(-2.0f64..2.0));
    let y = DMatrix::from_fn(n, 2, |i, e| (z[(i, 0)] + e as f64 * z[(i, 1)]).sin());
    let hypers = vec![
        (vec![0.2, 0.4, 0.0], 0.1, -2.0),
        (vec![0.5, 0.1, 0.3], -0.3, -2.5),
    ];
    let mut gp = RefGp::regression(&z, &y, &hypers);
    let m = DVector::from_column_slice(&[0.3, -0.2, 0.5]);
    for scale in [1e-4, 0.3] {
        let b = DMatrix::from_fn(a, a, |_, _| r.random_range(-1.0f64..1.0));
        let s = (&b * b.transpose() + DMatrix::identity(a, a) * 0.1) * scale;
        gp.stable = false;
        let (_, plain, _) = gp.moments(&m, &s);
        gp.stable = true;
        let (_, centred, _) = gp.moments(&m, &s);
        let gap = (&plain - &centred).amax() / plain.amax();
        assert!(gap < 1e-10, "scale {scale}: {plain} vs {centred}");
    }
}
