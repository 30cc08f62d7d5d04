//! The sampled policy evaluation (`core::particles`) on the unicycle's own
//! blocks: the linear sine-saturated policy on 10 states (P_ψ = 22, its
//! gradient through the policy's tangents along the particles'
//! sensitivities) and the saturating cost with two angles through sin/cos
//! (its gradient through the cost's pullback), over trained standard and
//! integral models.
//!
//! Reference: central differences of J_P(ψ) over all 22 parameters with
//! the particles' random numbers fixed (the estimate is then a smooth
//! function of ψ), error < 1e-6 of the gradient's largest entry, as
//! `core::particles`' own tests on the pendulum-sized blocks.

use crate::core::moments::Gaussian;
use crate::core::particles::tests::assert_gradient_matches_central_differences;
use crate::core::particles::{ParticleEvaluator, ParticleOptions};
use crate::experiment::learning_cost;

use super::propagate_unicycle::{test_params, trained_model, unicycle, unicycle_controller};

fn check(method: &str) {
    let system = unicycle();
    let cost = learning_cost(system.as_ref()).unwrap();
    let model = trained_model(method);
    let x0 = Gaussian {
        mean: system.initial_mean(),
        cov: system.initial_covariance(),
    };
    let options = ParticleOptions {
        particles: 5,
        seed: 11,
        observation_noise: true,
    };
    let ev = ParticleEvaluator::new(&model, &cost, &x0, 6, &options).unwrap();
    let mut policy = unicycle_controller(&test_params());
    // The sampled paths through the unstable plant's model are stiff in ψ
    // (|dJ_P/dψ| up to 24 over 6 steps): the central difference's error
    // shrinks as h² onto the analytic value (1e-4 at h = 1e-5, 4e-5 at
    // 1e-6), so h = 1e-7, where round-off (≈ 1e-8) is still far below the
    // tolerance.
    assert_gradient_matches_central_differences(&ev, &mut policy, 1e-7, 1e-9, 1e-13, method);
}

#[test]
fn unicycle_particle_gradient_matches_central_differences_standard() {
    check("standard");
}

#[test]
fn unicycle_particle_gradient_matches_central_differences_integral() {
    check("integral");
}
