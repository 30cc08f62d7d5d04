//! End-to-end tests of the propagation through the real [`DynamicsModel`]
//! (trained with [`DynamicsModel::train`] on pendulum transitions simulated
//! by `crate::sim` under uniformly random torques), the pendulum's controller
//! as the experiment builds it (angle features [θ̇, sin θ, cos θ] → RBF
//! network → sine saturation to ±3 N m, `experiment::controller`) and the
//! pendulum cost (1 + cos θ)/2 (`experiment::learning_cost`), for the
//! standard, integral and derivative methods (issue #4's proof of MATH.md §6).
//!
//! References:
//! - dJ/dψ: sixth-order central differences of J(ψ) in every policy
//!   parameter (built on `tests::fd_value_gradient`; why not plain central
//!   differences at h = 1e-5: see [`FD_STEP`]), relative error
//!   ‖g − g_fd‖ / ‖(g + g_fd)/2‖ (`moments::testing::rel_err`, PILCO's
//!   `checkgrad` measure) below 1e-5 (MATH.md §6).
//! - one-step Jacobians: sixth-order central differences of
//!   `Propagator::step` (built on `moments::testing::fd_input_jacobians`,
//!   symmetric Σ perturbations).
//! - propagated moments: Monte Carlo rollouts through the same trained model
//!   (next state drawn from its one-step predictive distribution at each
//!   sampled (x, u)) and the same deterministic policy.

use std::sync::OnceLock;
use std::time::Instant;

use nalgebra::{DMatrix, DVector};
use rand::Rng;
use rand_distr::StandardNormal;

use crate::core::cost::Cost;
use crate::core::data::Transitions;
use crate::core::dynamics::{DynamicsModel, TrainOptions};
use crate::core::moments::testing::{
    compare_input_jacobians, fd_input_jacobians, random_vector, rel_err, rng,
};
use crate::core::moments::{Gaussian, GaussianBlock, InputJacobians, Moments, ParametricBlock};
use crate::core::policy::rbf::RbfPolicy;
use crate::core::propagate::tests::fd_value_gradient;
use crate::core::propagate::*;
use crate::core::relations::Method;
use crate::sim::pendulum::{Pendulum, PendulumParams};

/// RBF centres of the test controller (the experiment uses 20; fewer keep
/// the 6P value evaluations of the finite differences fast).
const CENTRES: usize = 8;
/// Prediction horizon of the value-gradient checks.
const HORIZON: usize = 20;

fn pendulum() -> Pendulum {
    Pendulum::new(PendulumParams::paper()).unwrap()
}

use super::training::{pendulum_data, spec};

/// Which of the three cached test models belongs to `method`.
fn model_slot(method: Method) -> usize {
    match method {
        Method::Standard => 0,
        Method::Integral => 1,
        Method::Derivative => 2,
        other => panic!("no trained test model for {other:?}"),
    }
}

/// The 120 transitions (3 rollouts × 40 steps) the test models train on.
pub(super) fn training_data() -> Transitions {
    pendulum_data(3, 40, 11)
}

/// The trained model of each method, trained once per test binary on 120
/// transitions (3 rollouts × 40 steps) with the default budget.
pub(super) fn trained(method: Method) -> &'static DynamicsModel {
    static MODELS: [OnceLock<DynamicsModel>; 3] =
        [OnceLock::new(), OnceLock::new(), OnceLock::new()];
    let k = model_slot(method);
    MODELS[k].get_or_init(|| {
        let data = training_data();
        let t = Instant::now();
        let m = DynamicsModel::train(spec(method), &data, &TrainOptions::default()).unwrap();
        println!(
            "{}: trained on {} transitions in {:.2} s",
            method.name(),
            data.len(),
            t.elapsed().as_secs_f64()
        );
        m
    })
}

/// Policy parameters for the tests (layout of `RbfPolicy`: centres N × A,
/// pseudo-targets N × U, log length-scales A × U, column-major, A = 3 for
/// [θ̇, sin θ, cos θ], U = 1). The 8 centres sit near a grid over the region
/// the data cover, θ̇ ∈ {−1.5, −0.5, 0.5, 1.5} × θ ∈ {±0.6} (jittered by
/// N(0, 0.1²)), about one length-scale apart, so the centres' Gram matrix is
/// well conditioned and the network is smooth on the scale of its
/// length-scales (randomly drawn centres that nearly coincide give
/// weights β = (K + σ_π² I)⁻¹ t of hundreds and a J that varies on a scale
/// of 10⁻², which no finite difference resolves). Pseudo-targets
/// N(0, `target_std`²) (unsquashed: 1 drives the actions well into the
/// ±3 N m saturation); log length-scales the experiment's (0 for θ̇, ln 0.7
/// for sin/cos) ± N(0, 0.1²).
pub(super) fn policy_params(seed: u64, target_std: f64) -> DVector<f64> {
    let mut r = rng(seed);
    let mut normal = || r.sample::<f64, _>(StandardNormal);
    let (mut thd, mut th) = (Vec::new(), Vec::new());
    for a in [-1.5, -0.5, 0.5, 1.5] {
        for b in [-0.6, 0.6] {
            thd.push(a + 0.1 * normal());
            th.push(b + 0.1 * normal());
        }
    }
    assert_eq!(thd.len(), CENTRES);
    let mut p = thd;
    p.extend(th.iter().map(|t| t.sin()));
    p.extend(th.iter().map(|t| t.cos()));
    p.extend((0..CENTRES).map(|_| target_std * normal()));
    for base in [0.0, 0.7f64.ln(), 0.7f64.ln()] {
        p.push(base + 0.1 * normal());
    }
    DVector::from_vec(p)
}

/// The pendulum controller of `experiment::controller` (trig features →
/// RBF with [`CENTRES`] centres → sine saturation to ±3) with parameters ψ.
pub(super) fn controller(psi: &DVector<f64>) -> Controller {
    let mut c = crate::experiment::controller(&pendulum(), Some(CENTRES), 5).unwrap();
    c.set_params(psi).unwrap();
    c
}

pub(super) fn cost() -> Cost {
    crate::experiment::learning_cost(&pendulum()).unwrap()
}

/// x_0 ~ N(μ_0, Σ_0): off the rest point, with correlated, non-trivial
/// spread (the paper's Σ_0 = 0.1² I, inflated and correlated).
pub(super) fn x0() -> Gaussian {
    Gaussian {
        mean: DVector::from_column_slice(&[0.3, 0.2]),
        cov: DMatrix::from_row_slice(2, 2, &[0.04, 0.012, 0.012, 0.03]),
    }
}

/// Sixth-order central differences of J(ψ) in every parameter:
/// g_k ≈ (45 D₁ − 9 D₂ + D₃)/(60h) with D_j = J(ψ + jh e_k) − J(ψ − jh e_k),
/// written with the plain central differences d_j = D_j/(2jh) of
/// [`fd_value_gradient`] as (90 d₁ − 36 d₂ + 6 d₃)/60.
/// Truncation error O(h⁶ J⁽⁷⁾), round-off ≈ 1.8 δ/h for an evaluation noise
/// δ of J.
fn fd6_value_gradient(
    value: &dyn Fn(&DVector<f64>) -> f64,
    p0: &DVector<f64>,
    h: f64,
) -> DVector<f64> {
    let d1 = fd_value_gradient(value, p0, h);
    let d2 = fd_value_gradient(value, p0, 2.0 * h);
    let d3 = fd_value_gradient(value, p0, 3.0 * h);
    (d1 * 90.0 - d2 * 36.0 + d3 * 6.0) / 60.0
}

fn column(v: &DVector<f64>) -> DMatrix<f64> {
    DMatrix::from_column_slice(v.len(), 1, v.as_slice())
}

/// Step of the finite differences of J in ψ. J through a trained model
/// carries round-off noise δ ≈ 1e-8 (standard, integral) to 5e-8
/// (derivative, whose reconstruction multiplies the position GP's output by
/// 2/Δt = 20): the trained GPs have signal std 20–40 with length-scales up
/// to ~50 (Δθ̇ is almost linear in θ̇), so K + σ²I has condition number
/// ~1e8 and the moment-matching sums cancel by that much (the same holds
/// for PILCO's `gp0`). Plain central differences at h = 1e-5 therefore err
/// by δ/h ≈ 1e-3; the sixth-order stencil at h = 0.02 balances round-off
/// (≈ 1e-6 relative) against truncation. Measured relative errors of the
/// analytic gradient at H = 20 (standard, integral, derivative): 6.1e-7,
/// 6.2e-7, 2.2e-6 at h = 0.02 (1.1e-6, 7e-7, 2.1e-6 before the moment
/// code kept its exponents O(1)) and 1.1e-6, 1e-6, 3.9e-6 at h = 0.01
/// (before); with the
/// stand-in GP of `test_blocks` (signal std ≤ 0.5, J noise-free to
/// 1e-12) the same controller and cost agree to 2e-8 (fourth order,
/// h = 1e-3), so the floor is the trained model's round-off, not the
/// gradient.
const FD_STEP: f64 = 0.02;

/// Checks dJ/dψ of `value_and_gradient` against sixth-order central
/// differences of J(ψ) through `model` (relative error < 1e-5); returns the
/// relative error.
fn check_value_gradient(model: &DynamicsModel, what: &str) -> f64 {
    let psi = policy_params(17, 1.0);
    let ctrl = controller(&psi);
    assert_eq!(ctrl.n_params(), psi.len());
    let c = cost();
    let x0 = x0();
    let t = Instant::now();
    let vg = Propagator::new(model, &ctrl, Some(&c))
        .unwrap()
        .value_and_gradient(&x0, HORIZON)
        .unwrap();
    let t_grad = t.elapsed().as_secs_f64();
    let value = |p: &DVector<f64>| {
        let cp = controller(p);
        Propagator::new(model, &cp, Some(&c))
            .unwrap()
            .value(&x0, HORIZON)
            .unwrap()
    };
    // The gradient path's value is the moments path's J.
    assert!((value(&psi) - vg.value).abs() < 1e-10 * vg.value);
    // Not a vacuous comparison: J is a sum of H costs in (0, 1), the
    // actions are spread (the saturation is exercised) and the gradient is
    // far from zero.
    assert!(
        vg.value > 0.0 && vg.value < HORIZON as f64,
        "J {}",
        vg.value
    );
    let su = vg.trajectory.actions.iter().map(|a| a.cov[(0, 0)]);
    assert!(
        su.fold(0.0, f64::max) > 1.0,
        "{what}: actions barely spread"
    );
    let gnorm = vg.gradient.norm();
    assert!(gnorm > 0.1, "{what}: ‖dJ/dψ‖ = {gnorm:e}");
    let t = Instant::now();
    let fd = fd6_value_gradient(&value, &psi, FD_STEP);
    let t_fd = t.elapsed().as_secs_f64();
    let err = rel_err(&column(&vg.gradient), &column(&fd));
    println!(
        "{what}: H = {HORIZON}, J = {:.6}, ‖dJ/dψ‖ = {gnorm:.4}, P = {}, relative error \
         {err:.2e}; value+gradient {t_grad:.3} s, 6P values {t_fd:.2} s",
        vg.value,
        psi.len()
    );
    assert!(
        err < 1e-5,
        "{what}: relative error {err:e}\nanalytic {}\nfinite differences {}",
        vg.gradient,
        fd
    );
    err
}

#[test]
fn value_gradient_matches_central_differences_standard_model() {
    // Reference: sixth-order central differences of J(ψ), h = 0.02 (see
    // FD_STEP); MATH.md §6: relative error < 1e-5.
    check_value_gradient(trained(Method::Standard), "standard");
}

#[test]
fn value_gradient_matches_central_differences_integral_model() {
    // Reference: as for the standard model.
    check_value_gradient(trained(Method::Integral), "integral");
}

#[test]
fn value_gradient_matches_central_differences_derivative_model() {
    // Reference: as for the standard model.
    check_value_gradient(trained(Method::Derivative), "derivative");
}

/// Sixth-order central differences of a function of (m, s):
/// (90 d₁ − 36 d₂ + 6 d₃)/60 from the plain central differences d_j at
/// step jh of `fd_input_jacobians` (symmetric Σ steps), as in
/// [`fd6_value_gradient`].
fn fd6_input_jacobians(
    f: &dyn Fn(&DVector<f64>, &DMatrix<f64>) -> Moments,
    m: &DVector<f64>,
    s: &DMatrix<f64>,
    h: f64,
) -> InputJacobians {
    let d: Vec<InputJacobians> = (1..=3)
        .map(|j| fd_input_jacobians(f, m, s, j as f64 * h))
        .collect();
    let r = |x: &dyn Fn(&InputJacobians) -> &DMatrix<f64>| {
        (x(&d[0]) * 90.0 - x(&d[1]) * 36.0 + x(&d[2]) * 6.0) / 60.0
    };
    InputJacobians {
        dmean_dm: r(&|j| &j.dmean_dm),
        dmean_ds: r(&|j| &j.dmean_ds),
        dcov_dm: r(&|j| &j.dcov_dm),
        dcov_ds: r(&|j| &j.dcov_ds),
        dio_dm: r(&|j| &j.dio_dm),
        dio_ds: r(&|j| &j.dio_ds),
    }
}

/// Checks `step_with_jacobians` (dμ'/dμ, dμ'/dΣ, dΣ'/dμ, dΣ'/dΣ, dμ'/dψ,
/// dΣ'/dψ) against sixth-order central differences of `step` through
/// `model` (steps [`STEP_FD_STEP`] in μ, a tenth of it in Σ, [`FD_STEP`]
/// in ψ: the one-step moments carry the round-off noise described at
/// [`FD_STEP`]); returns the worst relative error.
fn check_step_jacobians(model: &DynamicsModel, what: &str, tol: f64) -> f64 {
    let psi = policy_params(17, 1.0);
    let ctrl = controller(&psi);
    let x = x0();
    let prop = Propagator::new(model, &ctrl, None).unwrap();
    let (_, j) = prop.step_with_jacobians(&x).unwrap();
    let h = STEP_FD_STEP;
    let as_moments = |m: &DVector<f64>, s: &DMatrix<f64>| {
        let p = prop
            .step(&Gaussian {
                mean: m.clone(),
                cov: s.clone(),
            })
            .unwrap();
        Moments {
            mean: p.next.mean,
            cov: p.next.cov,
            io: DMatrix::zeros(2, 2),
        }
    };
    // μ and ψ are of order one; Σ's entries are 0.01–0.04, so its steps
    // are ten times smaller (Σ ± 3h must stay positive definite).
    let fd_mu = fd6_input_jacobians(&as_moments, &x.mean, &x.cov, h);
    let fd_sigma = fd6_input_jacobians(&as_moments, &x.mean, &x.cov, 0.1 * h);
    let fd = InputJacobians {
        dmean_ds: fd_sigma.dmean_ds,
        dcov_ds: fd_sigma.dcov_ds,
        dio_ds: fd_sigma.dio_ds,
        ..fd_mu
    };
    println!("{what}: checking one-step Jacobians");
    let an = InputJacobians {
        dmean_dm: j.dmean_dmean.clone(),
        dmean_ds: j.dmean_dcov.clone(),
        dcov_dm: j.dcov_dmean.clone(),
        dcov_ds: j.dcov_dcov.clone(),
        dio_dm: DMatrix::zeros(4, 2),
        dio_ds: DMatrix::zeros(4, 4),
    };
    let worst_in = compare_input_jacobians(&an, &fd, 2, tol);
    let next = |p: &DVector<f64>| {
        let cp = controller(p);
        let g = Propagator::new(model, &cp, None)
            .unwrap()
            .step(&x)
            .unwrap()
            .next;
        (g.mean, DVector::from_column_slice(g.cov.as_slice()))
    };
    let mut fd_m = DMatrix::zeros(2, psi.len());
    let mut fd_s = DMatrix::zeros(4, psi.len());
    for k in 0..psi.len() {
        let d = |step: f64| {
            let mut pp = psi.clone();
            pp[k] += step;
            let up = next(&pp);
            pp[k] -= 2.0 * step;
            let dn = next(&pp);
            ((up.0 - dn.0) / (2.0 * step), (up.1 - dn.1) / (2.0 * step))
        };
        let (m1, s1) = d(FD_STEP);
        let (m2, s2) = d(2.0 * FD_STEP);
        let (m3, s3) = d(3.0 * FD_STEP);
        fd_m.set_column(k, &((m1 * 90.0 - m2 * 36.0 + m3 * 6.0) / 60.0));
        fd_s.set_column(k, &((s1 * 90.0 - s2 * 36.0 + s3 * 6.0) / 60.0));
    }
    let em = rel_err(&j.dmean_dparams, &fd_m);
    let es = rel_err(&j.dcov_dparams, &fd_s);
    println!(
        "{what}: one-step Jacobians, worst in (μ, Σ) {worst_in:.2e}, dμ'/dψ {em:.2e}, \
         dΣ'/dψ {es:.2e}"
    );
    assert!(em < tol, "{what}: dμ'/dψ {em:e}");
    assert!(es < tol, "{what}: dΣ'/dψ {es:e}");
    worst_in.max(em).max(es)
}

/// Step in μ of the one-step Jacobian checks.
const STEP_FD_STEP: f64 = 0.01;

#[test]
fn step_jacobians_match_central_differences_through_trained_models() {
    // Reference: sixth-order central differences of `Propagator::step` in
    // μ, Σ (symmetric perturbations) and ψ, relative error < 1e-4: the
    // differences are limited by the round-off noise of Σ' (see FD_STEP),
    // measured errors 3e-6 … 3e-5.
    for method in [Method::Standard, Method::Integral, Method::Derivative] {
        check_step_jacobians(trained(method), method.name(), 1e-4);
    }
}

/// The deterministic action of the test controller at a known state,
/// computed independently of the moment code: the RBF network of
/// `RbfPolicy::act` on [θ̇, sin θ, cos θ], then u = 3 (9 sin ũ + sin 3ũ)/8
/// (MATH.md §4).
fn act_direct(policy: &RbfPolicy, x: &DVector<f64>) -> f64 {
    let z = DVector::from_column_slice(&[x[0], x[1].sin(), x[1].cos()]);
    let ut = policy.act(&z).unwrap()[0];
    3.0 * (9.0 * ut.sin() + (3.0 * ut).sin()) / 8.0
}

/// Monte Carlo rollouts of `steps` steps through `model`: x_0 ~ N(μ_0, Σ_0),
/// u_t the policy's deterministic action at x_t, and x_{t+1} drawn from the
/// model's one-step predictive distribution at (x_t, u_t): the modelled
/// changes Δs from the GP's posterior (mean + posterior std × N(0, 1), one
/// independent draw per output, as PILCO's moment matching assumes),
/// the reconstructed ones Δŝ = M [x; u; Δs] + κ, κ ~ N(0, Σ_κ) (eq. 7;
/// M and Σ_κ of the model's structure). Returns the sample mean and
/// covariance after each step.
fn monte_carlo_rollouts(
    model: &DynamicsModel,
    policy: &RbfPolicy,
    x0: &Gaussian,
    steps: usize,
    n: usize,
    seed: u64,
) -> Vec<(DVector<f64>, DMatrix<f64>)> {
    let st = model.structure();
    let (d, e) = (st.state_dim, st.n_modelled());
    let mut r = rng(seed);
    let l0 = x0.cov.clone().cholesky().unwrap().l();
    let mut xs: Vec<DVector<f64>> = (0..n)
        .map(|_| &x0.mean + &l0 * random_vector(&mut r, d, 1.0))
        .collect();
    let mut out = Vec::with_capacity(steps);
    for _ in 0..steps {
        let us: Vec<f64> = xs.iter().map(|x| act_direct(policy, x)).collect();
        let mut z = DMatrix::zeros(n, st.gp_input_dim());
        for (i, x) in xs.iter().enumerate() {
            let zi = st.gp_input(x.as_slice(), &[us[i]]);
            z.row_mut(i).copy_from_slice(&zi);
        }
        let (mean, var) = model.gp().predict(&z).unwrap();
        for (i, x) in xs.iter_mut().enumerate() {
            let ds: Vec<f64> = (0..e)
                .map(|j| mean[(i, j)] + var[(i, j)].sqrt() * r.sample::<f64, _>(StandardNormal))
                .collect();
            let mut xi: Vec<f64> = x.iter().copied().collect();
            xi.push(us[i]);
            xi.extend_from_slice(&ds);
            let mut next = x.clone();
            for (j, &k) in st.modelled.iter().enumerate() {
                next[k] += ds[j];
            }
            for (row, &k) in st.reconstructed.iter().enumerate() {
                let v: f64 = (0..xi.len()).map(|c| st.m[(row, c)] * xi[c]).sum();
                next[k] += v + model.kappa_var()[row].sqrt() * r.sample::<f64, _>(StandardNormal);
            }
            *x = next;
        }
        let mean = xs.iter().fold(DVector::zeros(d), |a, x| a + x) / n as f64;
        let cov = xs.iter().fold(DMatrix::zeros(d, d), |a, x| {
            let c = x - &mean;
            a + &c * c.transpose()
        }) / (n - 1) as f64;
        out.push((mean, cov));
    }
    out
}

/// The RBF policy of [`controller`] with parameters ψ, on its own.
fn rbf(psi: &DVector<f64>) -> RbfPolicy {
    let n = CENTRES;
    let p = psi.as_slice();
    RbfPolicy::new(
        DMatrix::from_column_slice(n, 3, &p[..3 * n]),
        DMatrix::from_column_slice(n, 1, &p[3 * n..4 * n]),
        DMatrix::from_column_slice(3, 1, &p[4 * n..]),
    )
    .unwrap()
}

/// Tolerances of the Monte Carlo comparison (see the tests).
struct McTolerance {
    /// Mean: this many standard errors plus `mean_sd` standard deviations.
    mean_se: f64,
    mean_sd: f64,
    /// Standard deviations: relative gap.
    std_rel: f64,
    /// Correlation of θ̇ and θ: absolute gap.
    corr: f64,
}

/// Compares the propagated trajectory with Monte Carlo rollouts through the
/// same model and policy over `steps` steps; returns the largest gaps
/// (mean gap in standard deviations, relative std gap, correlation gap).
fn check_against_monte_carlo(
    model: &DynamicsModel,
    what: &str,
    steps: usize,
    n: usize,
    tol: &McTolerance,
) -> [f64; 3] {
    let psi = policy_params(17, MC_TARGET_STD);
    let ctrl = controller(&psi);
    let policy = rbf(&psi);
    let x0 = x0();
    // The direct action is the controller's (zero input variance; the
    // controller's RBF adds 1e-6 to ũ's variance, which the saturation
    // sees as a factor e^(−v/2)).
    let mut r = rng(29);
    for _ in 0..5 {
        let x = &x0.mean + random_vector(&mut r, 2, 0.5);
        let (a, b) = (ctrl.act(&x).unwrap()[0], act_direct(&policy, &x));
        assert!((a - b).abs() < 1e-5, "controller {a} vs direct {b}");
    }
    let traj = Propagator::new(model, &ctrl, None)
        .unwrap()
        .trajectory(&x0, steps)
        .unwrap();
    let t = Instant::now();
    let mc = monte_carlo_rollouts(model, &policy, &x0, steps, n, 23);
    let secs = t.elapsed().as_secs_f64();
    let rho = |c: &DMatrix<f64>| c[(0, 1)] / (c[(0, 0)] * c[(1, 1)]).sqrt();
    let mut worst = [0.0f64; 3];
    for (t, (mc_mean, mc_cov)) in mc.iter().enumerate() {
        let pred = &traj.states[t + 1];
        for e in 0..2 {
            let sd = mc_cov[(e, e)].sqrt();
            let se = sd / (n as f64).sqrt();
            let dm = (pred.mean[e] - mc_mean[e]).abs();
            worst[0] = worst[0].max(dm / sd);
            assert!(
                dm < tol.mean_se * se + tol.mean_sd * sd,
                "{what} step {} mean {e}: {} vs MC {} (sd {sd})",
                t + 1,
                pred.mean[e],
                mc_mean[e]
            );
            let ps = pred.cov[(e, e)].sqrt();
            worst[1] = worst[1].max((ps - sd).abs() / sd);
            assert!(
                (ps - sd).abs() < tol.std_rel * sd,
                "{what} step {} std {e}: {ps} vs MC {sd}",
                t + 1
            );
        }
        let dr = (rho(&pred.cov) - rho(mc_cov)).abs();
        worst[2] = worst[2].max(dr);
        assert!(
            dr < tol.corr,
            "{what} step {} correlation: {} vs MC {}",
            t + 1,
            rho(&pred.cov),
            rho(mc_cov)
        );
    }
    println!(
        "{what}: {steps} steps, {n} MC rollouts in {secs:.2} s; worst mean gap {:.3} sd, \
         std gap {:.1} %, correlation gap {:.3}",
        worst[0],
        100.0 * worst[1],
        worst[2]
    );
    worst
}

/// Pseudo-target spread of the Monte Carlo tests' policy: actions up to
/// about ±2 N m, milder than the gradient tests' so that the state stays
/// close to Gaussian (a policy that splits the state distribution into two
/// modes — some rollouts pushed to −3 N m, the rest not — defeats any
/// Gaussian approximation, which is not what these tests are about).
const MC_TARGET_STD: f64 = 0.5;

#[test]
fn propagation_matches_monte_carlo_through_trained_standard_model() {
    // Reference: 20 000 Monte Carlo rollouts through the same trained model
    // and policy (monte_carlo_rollouts). Moment matching is exact per block
    // but approximates the state (and the features, the action) as Gaussian
    // after each step, so the stated tolerance, over 5 steps, is: means
    // within 4 standard errors + 3 % of the state's std, stds within 6 %,
    // the θ̇–θ correlation within 0.05.
    let tol = McTolerance {
        mean_se: 4.0,
        mean_sd: 0.03,
        std_rel: 0.06,
        corr: 0.05,
    };
    check_against_monte_carlo(trained(Method::Standard), "standard", 5, 20_000, &tol);
}

#[test]
fn propagation_matches_monte_carlo_through_trained_integral_model() {
    // Reference and tolerance as for the standard model.
    let tol = McTolerance {
        mean_se: 4.0,
        mean_sd: 0.03,
        std_rel: 0.06,
        corr: 0.05,
    };
    check_against_monte_carlo(trained(Method::Integral), "integral", 5, 20_000, &tol);
}

/// The FITC model of each method (`TrainOptions::sparse`: threshold 50,
/// 30 inducing inputs, hyperparameters on a 100-transition subset), trained
/// once per test binary on 240 transitions (6 rollouts × 40 steps).
pub(super) fn trained_sparse(method: Method) -> &'static DynamicsModel {
    static MODELS: [OnceLock<DynamicsModel>; 3] =
        [OnceLock::new(), OnceLock::new(), OnceLock::new()];
    let k = model_slot(method);
    MODELS[k].get_or_init(|| {
        let data = pendulum_data(6, 40, 13);
        let opts = TrainOptions {
            sparse: Some(crate::core::gp::sparse::SparseOptions {
                threshold: 50,
                inducing: 30,
                subset: 100,
                ..Default::default()
            }),
            ..TrainOptions::default()
        };
        let t = Instant::now();
        let m = DynamicsModel::train(spec(method), &data, &opts).unwrap();
        println!(
            "{} (FITC): trained on {} transitions in {:.2} s",
            method.name(),
            data.len(),
            t.elapsed().as_secs_f64()
        );
        assert!(m.metrics().sparse, "{method:?}: the model is not sparse");
        assert_eq!(m.gp().n_support(), 30);
        m
    })
}

// Through FITC models J used to be too noisy for finite differences
// (relative error 2e-3 standard, 4.8e-3 integral): K_mm of the trained
// models is nearly singular, inv_k = K_mm⁻¹ − B⁻¹ had entries up to 1e7
// and S_aa = ΣW∘Q + α² − M² (W = ββᵀ − inv_k) cancelled them against
// rounding errors of the Q_ij. Two changes made it clean: the moment code
// keeps the exponent of Q_ij O(1) (α² factored out, `moments::gp`), and
// K_mm carries the ridge `gp::sparse::FITC_RIDGE` α². Measured relative
// errors now (standard, integral): 4.9e-6, 3.3e-6.
#[test]
fn value_gradient_matches_central_differences_sparse_models() {
    // Reference: sixth-order central differences of J(ψ), h = 0.02 (see
    // FD_STEP); MATH.md §6: relative error < 1e-5, through FITC models.
    for method in [Method::Standard, Method::Integral] {
        check_value_gradient(trained_sparse(method), &format!("{} (FITC)", method.name()));
    }
}

/// Relative round-off of the model's S (largest over outputs) at (m, s):
/// rms of second differences of S_aa along θ̇ at step 1e-6 over 30 points,
/// / √6, / S_aa. The exact moments are analytic in m, so their second
/// differences at that step are ~1e-12 of the curvature: this measures
/// rounding noise only.
fn moment_noise(model: &DynamicsModel, m: &DVector<f64>, s: &DMatrix<f64>) -> f64 {
    let vals: Vec<DMatrix<f64>> = (0..32)
        .map(|j| {
            let mut mj = m.clone();
            mj[0] += 1e-6 * j as f64;
            model.moments(&mj, s).unwrap().cov
        })
        .collect();
    let mut worst: f64 = 0.0;
    for e in 0..vals[0].nrows() {
        let ss: f64 = (1..31)
            .map(|j| (vals[j + 1][(e, e)] - 2.0 * vals[j][(e, e)] + vals[j - 1][(e, e)]).powi(2))
            .sum();
        worst = worst.max((ss / 30.0).sqrt() / 6f64.sqrt() / vals[0][(e, e)].abs());
    }
    worst
}

/// A Gaussian [θ̇, θ, u] for the one-model checks.
fn model_input() -> (DVector<f64>, DMatrix<f64>) {
    (
        DVector::from_column_slice(&[0.3, 0.2, 0.5]),
        DMatrix::from_row_slice(
            3,
            3,
            &[0.04, 0.012, 0.01, 0.012, 0.03, -0.005, 0.01, -0.005, 0.2],
        ),
    )
}

#[test]
fn fitc_and_full_model_moments_carry_little_round_off() {
    // Reference: smoothness (moment_noise). Measured: FITC 9e-7 (standard,
    // integral, derivative models alike; 2e-4 … 8e-4 before the FITC
    // ridge and the O(1) exponent), full models 2e-7 (7e-7 before). The
    // bound 3e-6 keeps sixth-order differences at FD_STEP under 1e-5.
    let (m, s) = model_input();
    for method in [Method::Standard, Method::Integral, Method::Derivative] {
        let sparse = moment_noise(trained_sparse(method), &m, &s);
        let full = moment_noise(trained(method), &m, &s);
        println!(
            "{}: relative round-off of S: FITC {sparse:.2e}, full {full:.2e}",
            method.name()
        );
        assert!(sparse < 3e-6, "{}: FITC {sparse:e}", method.name());
        assert!(full < 3e-6, "{}: full {full:e}", method.name());
    }
}

#[test]
fn sparse_model_jacobians_match_central_differences() {
    // Reference: sixth-order central differences (fd6_input_jacobians,
    // symmetric Σ steps, h = 0.02 in m and 0.002 in s) of the FITC model's
    // own one-step moments at a Gaussian [x; u], relative error < 5e-4;
    // then sixth-order differences of `Propagator::step` through it (as
    // for the full models), relative error < 1e-4. Plain central
    // differences at h = 1e-5 (`check_input_jacobians`, what this test
    // used while ignored) see the ~1e-6 relative round-off of S
    // (fitc_and_full_model_moments_carry_little_round_off) as 0.1-sized
    // errors. Even the sixth-order stencil errs by ≈ 1.8 δS/h ≈ 4e-6 on
    // dS/dm entries of ~1e-2 (δS ≈ 1e-6 S): measured 2.7e-4 / 2.0e-4 /
    // 9e-5 (standard, integral, derivative) at h = 0.02, 2.5e-4 and
    // 2.2e-4 (standard) at h = 0.01 and 0.03, while the analytic dS/dm is
    // smooth (checked below), hence 5e-4. One-step Jacobians measured
    // ≤ 6e-5.
    let (m, s) = model_input();
    for method in [Method::Standard, Method::Integral, Method::Derivative] {
        let model = trained_sparse(method);
        let (_, an) = model.moments_with_jacobians(&m, &s).unwrap();
        let f = |mm: &DVector<f64>, ss: &DMatrix<f64>| model.moments(mm, ss).unwrap();
        let fd_m = fd6_input_jacobians(&f, &m, &s, 2.0 * STEP_FD_STEP);
        let fd_s = fd6_input_jacobians(&f, &m, &s, 0.2 * STEP_FD_STEP);
        let fd = InputJacobians {
            dmean_ds: fd_s.dmean_ds,
            dcov_ds: fd_s.dcov_ds,
            dio_ds: fd_s.dio_ds,
            ..fd_m
        };
        let worst = compare_input_jacobians(&an, &fd, 3, 5e-4);
        // The analytic Jacobian is smooth where S is not: under steps of
        // 1e-7 in θ̇ it moves by ~3e-8 relative (measured).
        let mut mk = m.clone();
        mk[0] += 1e-7;
        let (_, ak) = model.moments_with_jacobians(&mk, &s).unwrap();
        let scatter = rel_err(&an.dcov_dm, &ak.dcov_dm);
        assert!(
            scatter < 1e-6,
            "{}: dS/dm moves by {scatter:e}",
            method.name()
        );
        println!(
            "{} (FITC): model Jacobians worst relative error {worst:.2e}",
            method.name()
        );
        check_step_jacobians(model, &format!("{} (FITC)", method.name()), 1e-4);
    }
}
