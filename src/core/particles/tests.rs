//! Checks of the particle evaluation: central finite differences of J_P
//! with the same random numbers (the gradient), an independent slow
//! implementation through [`DynamicsModel::predict_point`] (the value), and
//! moment matching's J in the many-particle limit where the Gaussian
//! approximation holds (Monte Carlo).

use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{ParticleEvaluator, ParticleOptions};
use crate::core::data::Transitions;
use crate::core::dynamics::DynamicsModel;
use crate::core::gp::SeArdHyper;
use crate::core::moments::{Gaussian, GaussianBlock, ParametricBlock};
use crate::core::propagate::test_blocks::{test_controller, test_cost};
use crate::core::propagate::{Controller, Propagator};
use crate::core::relations::{Method, ModelSpec, PositionVelocityPair};

const DT: f64 = 0.1;

/// Transitions of a damped pendulum x = [θ̇, θ] (semi-implicit Euler, written
/// here: no simulator in core) from random states and actions.
fn pendulum_data(n: usize, seed: u64) -> Transitions {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut s = DMatrix::zeros(n, 2);
    let mut a = DMatrix::zeros(n, 1);
    let mut nx = DMatrix::zeros(n, 2);
    for i in 0..n {
        let (w, th, u) = (
            rng.random_range(-2.0..2.0),
            rng.random_range(-1.5..1.5),
            rng.random_range(-2.0..2.0),
        );
        let w1 = w + DT * (u - 0.1 * w - 9.81 * f64::sin(th));
        s[(i, 0)] = w;
        s[(i, 1)] = th;
        a[(i, 0)] = u;
        nx[(i, 0)] = w1;
        nx[(i, 1)] = th + DT * w1;
    }
    Transitions::new(s, a, nx).unwrap()
}

fn hyper(a: usize, noise_std: f64, signal_std: f64) -> SeArdHyper {
    SeArdHyper {
        log_lengthscales: DVector::from_element(a, 0.8f64.ln()),
        log_signal_std: signal_std.ln(),
        log_noise_std: noise_std.ln(),
    }
}

/// The standard model: GPs on Δθ̇ and Δθ over z = [θ̇, sin θ, cos θ, u].
fn standard_model(n: usize) -> DynamicsModel {
    let spec = ModelSpec::standard(2, 1, DT, vec![1]);
    let h = [hyper(4, 0.02, 1.0), hyper(4, 0.01, 0.3)];
    DynamicsModel::from_hyperparameters(spec, &pendulum_data(n, 7), &h, &[]).unwrap()
}

/// Integral reconstruction of θ from θ̇ (one GP), with Σ_κ > 0.
fn integral_model(n: usize) -> DynamicsModel {
    let spec = ModelSpec::with_pairs(
        Method::Integral,
        2,
        1,
        DT,
        vec![1],
        vec![PositionVelocityPair {
            position: 1,
            velocity: 0,
        }],
    );
    DynamicsModel::from_hyperparameters(spec, &pendulum_data(n, 7), &[hyper(4, 0.02, 1.0)], &[1e-4])
        .unwrap()
}

fn x0() -> Gaussian {
    Gaussian {
        mean: DVector::from_column_slice(&[0.2, 0.3]),
        cov: DMatrix::from_row_slice(2, 2, &[0.01, 0.002, 0.002, 0.004]),
    }
}

/// Asserts that `ev`'s dJ_P/dψ at `policy`'s parameters matches central
/// differences of J_P with step `h` (same random numbers), entry by entry
/// within 1e-6 of the gradient's largest entry plus `floor`, and that the
/// value with the gradient equals the value alone within `value_tol`.
/// `policy`'s parameters are restored before it returns.
pub(crate) fn assert_gradient_matches_central_differences(
    ev: &ParticleEvaluator<'_>,
    policy: &mut Controller,
    h: f64,
    floor: f64,
    value_tol: f64,
    what: &str,
) {
    let p0 = policy.params();
    let vg = ev.value_and_gradient(policy).unwrap();
    assert!((vg.value - ev.value(policy).unwrap()).abs() < value_tol);
    let scale = vg.gradient.amax().max(1e-3);
    for i in 0..p0.len() {
        let mut p = p0.clone();
        p[i] += h;
        policy.set_params(&p).unwrap();
        let up = ev.value(policy).unwrap();
        p[i] -= 2.0 * h;
        policy.set_params(&p).unwrap();
        let down = ev.value(policy).unwrap();
        let fd = (up - down) / (2.0 * h);
        assert!(
            (fd - vg.gradient[i]).abs() < 1e-6 * scale + floor,
            "{what}, parameter {i}: analytic {} vs central difference {fd}",
            vg.gradient[i]
        );
    }
    policy.set_params(&p0).unwrap();
}

fn check_gradient(model: &DynamicsModel) {
    let cost = test_cost();
    let options = ParticleOptions {
        particles: 6,
        seed: 3,
        observation_noise: true,
    };
    let ev = ParticleEvaluator::new(model, &cost, &x0(), 12, &options).unwrap();
    let mut policy = test_controller(None);
    assert_gradient_matches_central_differences(&ev, &mut policy, 1e-6, 1e-8, 1e-14, "test policy");
}

#[test]
fn gradient_matches_central_differences_standard() {
    check_gradient(&standard_model(40));
}

#[test]
fn gradient_matches_central_differences_integral() {
    check_gradient(&integral_model(40));
}

/// The value against a slow particle loop of its own: the model's own point
/// prediction (`predict_point`: `PredictiveGp::predict`'s mean and variance,
/// the reconstruction's mean), the policy and the cost as blocks at a zero
/// covariance, with the evaluator's random numbers.
#[test]
fn value_matches_a_slow_loop_through_point_predictions() {
    for model in [standard_model(30), integral_model(30)] {
        let cost = test_cost();
        let options = ParticleOptions {
            particles: 5,
            seed: 11,
            observation_noise: true,
        };
        let h = 9;
        let ev = ParticleEvaluator::new(&model, &cost, &x0(), h, &options).unwrap();
        let policy = test_controller(None);
        let st = model.structure();
        let zero = DMatrix::zeros(2, 2);
        let mut total = 0.0;
        for p in 0..ev.particles() {
            let mut x: DVector<f64> = ev.starts.row(p).transpose();
            for t in 0..h {
                let y = DVector::from_fn(2, |i, _| x[i] + ev.obs_std[i] * ev.eps_obs[t][(p, i)]);
                let u = policy.moments(&y, &zero).unwrap().mean;
                let g = model.predict_point(x.as_slice(), u.as_slice()).unwrap();
                // The GP variance of each modelled state's change: the
                // reconstruction of the standard model and of θ's row
                // keep the modelled rows' variance as the GP's own.
                let z = DMatrix::from_row_slice(
                    1,
                    st.gp_input_dim(),
                    &st.gp_input(x.as_slice(), u.as_slice()),
                );
                let (_, var) = model.gp().predict(&z).unwrap();
                let mut dx = DVector::zeros(st.n_modelled());
                for e in 0..st.n_modelled() {
                    dx[e] = var[(0, e)].sqrt() * ev.eps_gp[t][(p, e)];
                }
                let mut xn = g.mean + &model.reconstruction().n_ds * dx;
                for i in 0..2 {
                    xn[i] += ev.kappa_std[i] * ev.eps_kappa[t][(p, i)];
                }
                x = xn;
                total += cost.moments(&x, &zero).unwrap().mean[0];
            }
        }
        let slow = total / ev.particles() as f64;
        let fast = ev.value(&policy).unwrap();
        assert!(
            (slow - fast).abs() < 1e-10 * slow.abs().max(1.0),
            "{slow} vs {fast}"
        );
    }
}

/// Monte Carlo: over many particles J_P approaches moment matching's J
/// where the state distribution stays close to Gaussian (a short horizon, a
/// narrow x_0, the policy on the latent state as the propagation has it).
#[test]
fn many_particles_approach_moment_matching_on_a_gaussian_problem() {
    let model = standard_model(60);
    let cost = test_cost();
    let policy = test_controller(None);
    let x0 = Gaussian {
        mean: DVector::from_column_slice(&[0.2, 0.3]),
        cov: DMatrix::from_row_slice(2, 2, &[1e-3, 0.0, 0.0, 1e-3]),
    };
    let h = 3;
    let mm = Propagator::new(&model, &policy, Some(&cost))
        .unwrap()
        .value(&x0, h)
        .unwrap();
    // Per-particle cost-to-go spread, for the Monte Carlo error.
    let one = |seed: u64| {
        let o = ParticleOptions {
            particles: 1,
            seed,
            observation_noise: false,
        };
        ParticleEvaluator::new(&model, &cost, &x0, h, &o)
            .unwrap()
            .value(&policy)
            .unwrap()
    };
    let samples: Vec<f64> = (0..4000).map(one).collect();
    let mean = samples.iter().sum::<f64>() / samples.len() as f64;
    let var = samples.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (samples.len() - 1) as f64;
    let se = (var / samples.len() as f64).sqrt();
    assert!(
        (mean - mm).abs() < 4.0 * se + 1e-3 * mm.abs(),
        "particles {mean} ± {se} vs moment matching {mm}"
    );
}

#[test]
fn no_particles_is_refused() {
    let model = standard_model(10);
    let cost = test_cost();
    let o = ParticleOptions {
        particles: 0,
        ..ParticleOptions::default()
    };
    assert!(ParticleEvaluator::new(&model, &cost, &x0(), 5, &o).is_err());
}
