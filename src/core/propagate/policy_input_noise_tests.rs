//! The policy seeing y = x + ε ([`Propagator::with_policy_input_noise`]).
//! References, per test: the closed-form linear-Gaussian recursion (exact
//! for a linear policy on states), Monte Carlo of one controller step
//! with sampled x and ε, central differences of J(ψ), the forward
//! accumulation for the adjoint gradient, and the limit σ² = 0 (the
//! noise-free prediction).

use nalgebra::{DMatrix, DVector};
use rand::Rng;
use rand_distr::StandardNormal;

use super::adjoint_tests::gap_of;
use super::test_blocks::{
    LinPolicy, gp_pendulum_dynamics, linear_feedback, test_cost, test_dynamics, test_x0,
    trig_controller,
};
use super::tests::fd_value_gradient;
use super::*;
use crate::core::moments::testing::{rel_err, rng};

fn noise() -> DVector<f64> {
    // Of the order of x_0's own variances (0.02, 0.01), so a formula that
    // ignores the noise, or lets it into cov(x, u), is off by O(1).
    DVector::from_column_slice(&[0.015, 0.012])
}

#[test]
fn zero_noise_is_the_noise_free_prediction() {
    // Limit: σ² = 0 must give the noise-free trajectory, J and dJ/dψ (the
    // noisy path recomputes the policy's features on its own layout, so
    // equality is to round-off, not bit for bit).
    let dynamics = gp_pendulum_dynamics(40, 3);
    let cost = test_cost();
    let ctrl = trig_controller(None);
    let x0 = test_x0();
    let plain = Propagator::new(&dynamics, &ctrl, Some(&cost))
        .unwrap()
        .value_and_gradient(&x0, 20)
        .unwrap();
    let zero = Propagator::new(&dynamics, &ctrl, Some(&cost))
        .unwrap()
        .with_policy_input_noise(DVector::zeros(2))
        .unwrap()
        .value_and_gradient(&x0, 20)
        .unwrap();
    assert!((plain.value - zero.value).abs() < 1e-12);
    assert!((&plain.gradient - &zero.gradient).amax() < 1e-10);
    for (a, b) in plain.trajectory.states.iter().zip(&zero.trajectory.states) {
        assert!((&a.mean - &b.mean).amax() < 1e-12);
        assert!((&a.cov - &b.cov).amax() < 1e-12);
    }
}

#[test]
fn linear_policy_on_noisy_states_is_exact() {
    // Reference: for x' = G_x x + G_u u, u = W (x + ε) + b, ε ~ N(0, N):
    // μ' = A μ + G_u b, Σ' = A Σ Aᵀ + G_u W N Wᵀ G_uᵀ with A = G_x + G_u W;
    // the action u ~ N(W μ + b, W (Σ + N) Wᵀ) and cov(x, u) = Σ Wᵀ.
    let (dyn_, ctrl, w, b) = linear_feedback();
    let x0 = test_x0();
    let n = DMatrix::from_diagonal(&noise());
    let prop = Propagator::new(&dyn_, &ctrl, None)
        .unwrap()
        .with_policy_input_noise(noise())
        .unwrap();
    let traj = prop.trajectory(&x0, 30).unwrap();
    let gx = dyn_.g.columns(0, 2).into_owned();
    let gu = dyn_.g.columns(2, 1).into_owned();
    let a = &gx + &gu * &w;
    let (mut mu, mut sig) = (x0.mean.clone(), x0.cov.clone());
    for t in 1..=30 {
        let act = &traj.actions[t - 1];
        assert!((&act.mean - (&w * &mu + &b)).norm() < 1e-12);
        assert!((&act.cov - &w * (&sig + &n) * w.transpose()).norm() < 1e-12);
        mu = &a * &mu + &gu * &b;
        sig = &a * &sig * a.transpose() + &gu * &w * &n * w.transpose() * gu.transpose();
        assert!((&traj.states[t].mean - &mu).norm() < 1e-12, "step {t}");
        assert!((&traj.states[t].cov - &sig).norm() < 1e-12, "step {t}");
    }
    let step = prop.step(&x0).unwrap();
    assert!((&step.state_action_cov - &x0.cov * w.transpose()).norm() < 1e-14);
}

#[test]
fn noisy_controller_step_matches_monte_carlo() {
    // Reference: 200 000 draws x ~ N(μ, Σ), ε ~ N(0, N), u = π(x + ε) by
    // the controller's deterministic action: a policy linear in
    // [θ̇, sin θ, cos θ] (PILCO's angle features), so the action's mean and
    // variance are exact; cov(x, u) is exact in its θ̇ term and PILCO's
    // noise-free approximation in the feature terms (off by a factor of
    // about exp(−N_θθ/2) ≈ 0.994 here). Tolerances: 4 standard errors plus
    // 1 % of the spread. The noise-free prediction must miss the same
    // draws, so the test tells the two apart.
    let dynamics = gp_pendulum_dynamics(40, 3);
    let policy = LinPolicy {
        w: DMatrix::from_row_slice(1, 3, &[0.8, -1.5, 0.6]),
        b: DVector::from_column_slice(&[0.3]),
    };
    let ctrl = Controller::with_angle_features(2, &[1], Box::new(policy), None).unwrap();
    let x0 = test_x0();
    let plain = Propagator::new(&dynamics, &ctrl, None)
        .unwrap()
        .step(&x0)
        .unwrap();
    let pred = Propagator::new(&dynamics, &ctrl, None)
        .unwrap()
        .with_policy_input_noise(noise())
        .unwrap()
        .step(&x0)
        .unwrap();
    let l = x0.cov.clone().cholesky().unwrap().l();
    let sd_n = noise().map(f64::sqrt);
    let mut r = rng(11);
    let draws = 200_000;
    let (mut su, mut suu) = (0.0, 0.0);
    let mut sx = DVector::zeros(2);
    let mut sxu = DVector::zeros(2);
    for _ in 0..draws {
        let z = DVector::from_fn(2, |_, _| r.sample::<f64, _>(StandardNormal));
        let x = &x0.mean + &l * z;
        let y = DVector::from_fn(2, |i, _| {
            x[i] + sd_n[i] * r.sample::<f64, _>(StandardNormal)
        });
        let u = ctrl.act(&y).unwrap()[0];
        su += u;
        suu += u * u;
        sx += &x;
        sxu += &x * u;
    }
    let k = draws as f64;
    let mean = su / k;
    let var = suu / k - mean * mean;
    let cov_xu = (sxu / k) - (sx / k) * mean;
    let sd = var.sqrt();
    let se = sd / k.sqrt();
    let ok = |p: &StepPrediction| {
        let dm = (p.action.mean[0] - mean).abs();
        let ds = (p.action.cov[(0, 0)].sqrt() - sd).abs();
        let dc = (0..2)
            .map(|i| (p.state_action_cov[(i, 0)] - cov_xu[i]).abs() / (x0.cov[(i, i)].sqrt() * sd))
            .fold(0.0, f64::max);
        (
            dm < 4.0 * se + 0.01 * sd,
            ds < 4.0 * se + 0.01 * sd,
            dc < 0.01,
            (dm, ds, dc),
        )
    };
    let (m_ok, s_ok, c_ok, gaps) = ok(&pred);
    assert!(
        m_ok && s_ok && c_ok,
        "noisy: {gaps:?}; MC mean {mean}, sd {sd}, cov {cov_xu}"
    );
    let (_, s_plain, _, gaps) = ok(&plain);
    assert!(
        !s_plain,
        "the noise-free action should be too narrow: {gaps:?}"
    );
}

#[test]
fn noisy_value_gradient_matches_central_differences_and_forward() {
    // References: central differences of J(ψ) (MATH.md §6: relative < 1e-5)
    // and the forward accumulation (equal to round-off), through a GP model,
    // angle features and sine saturation with the policy seeing y = x + ε.
    let dynamics = gp_pendulum_dynamics(40, 3);
    let cost = test_cost();
    let ctrl = trig_controller(None);
    let x0 = test_x0();
    let h_steps = 30;
    let prop = |c: &Controller| {
        Propagator::new(&dynamics, c, Some(&cost))
            .unwrap()
            .with_policy_input_noise(noise())
            .unwrap()
            .value(&x0, h_steps)
            .unwrap()
    };
    let built = Propagator::new(&dynamics, &ctrl, Some(&cost))
        .unwrap()
        .with_policy_input_noise(noise())
        .unwrap();
    let vg = built.value_and_gradient(&x0, h_steps).unwrap();
    let plain = Propagator::new(&dynamics, &ctrl, Some(&cost))
        .unwrap()
        .value(&x0, h_steps)
        .unwrap();
    assert!(
        (vg.value - plain).abs() > 1e-4,
        "the noise should move J: {} vs {plain}",
        vg.value
    );
    let value = |p: &DVector<f64>| prop(&trig_controller(Some(p)));
    assert!((value(&ctrl.params()) - vg.value).abs() < 1e-12);
    let fd = fd_value_gradient(&value, &ctrl.params(), 1e-6);
    let err = rel_err(
        &DMatrix::from_column_slice(fd.len(), 1, fd.as_slice()),
        &DMatrix::from_column_slice(fd.len(), 1, vg.gradient.as_slice()),
    );
    assert!(
        err < 1e-5,
        "relative error {err:e}: {fd} vs {}",
        vg.gradient
    );
    gap_of(&built, &x0, h_steps, "GP with features, noisy policy input");
}

#[test]
fn bad_noise_is_an_error() {
    let dyn_ = test_dynamics();
    let ctrl = trig_controller(None);
    let prop = || Propagator::new(&dyn_, &ctrl, None).unwrap();
    assert!(matches!(
        prop().with_policy_input_noise(DVector::zeros(3)),
        Err(CoreError::DimensionMismatch { .. })
    ));
    for bad in [-1e-3, f64::NAN, f64::INFINITY] {
        let r = prop().with_policy_input_noise(DVector::from_column_slice(&[0.01, bad]));
        assert!(matches!(r, Err(CoreError::InvalidSpec(_))), "{bad}");
    }
}
