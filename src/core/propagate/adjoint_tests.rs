//! The adjoint dJ/dψ ([`Propagator::value_and_gradient`]) against the
//! forward accumulation it replaced ([`Propagator::value_and_gradient_forward`],
//! kept test-only as the reference): the same J, trajectory and gradient to
//! round-off, through every kind of dynamics the propagation serves — the
//! analytic test blocks (the [`crate::core::dynamics::Dynamics`] default
//! pullback through an explicit Jacobian), a GP model with features, the
//! trained pendulum models of each method (full and FITC), and the trained
//! unicycle models (10 states, 2 actions, the linear policy).
//!
//! Tolerance: ‖g_adj − g_fwd‖ / ‖g_fwd‖ < 1e-10. Both sum the same
//! products in a different order, so they differ by rounding only
//! (measured ≤ 1e-13); a wrong pullback of any block shows as O(1).

use nalgebra::DVector;

use super::test_blocks::{
    gp_pendulum_dynamics, test_controller, test_cost, test_dynamics, test_x0, trig_controller,
};
use super::*;
use crate::core::moments::GaussianBlock;
use crate::core::relations::Method;

/// Compares the two paths at one (dynamics, controller, cost, x_0, H);
/// returns the relative gradient gap.
fn gap(
    dynamics: &dyn Dynamics,
    ctrl: &Controller,
    cost: &dyn GaussianBlock,
    x0: &Gaussian,
    horizon: usize,
    what: &str,
) -> f64 {
    let prop = Propagator::new(dynamics, ctrl, Some(cost)).unwrap();
    let adj = prop.value_and_gradient(x0, horizon).unwrap();
    let fwd = prop.value_and_gradient_forward(x0, horizon).unwrap();
    assert!(
        (adj.value - fwd.value).abs() <= 1e-12 * fwd.value.abs().max(1.0),
        "{what}: J {} vs {}",
        adj.value,
        fwd.value
    );
    for (a, b) in adj.trajectory.states.iter().zip(&fwd.trajectory.states) {
        assert!((&a.mean - &b.mean).amax() < 1e-12, "{what}: states");
        assert!((&a.cov - &b.cov).amax() < 1e-12, "{what}: states");
    }
    assert_eq!(adj.trajectory.actions.len(), fwd.trajectory.actions.len());
    assert!(fwd.gradient.norm() > 1e-6, "{what}: gradient all but zero");
    let rel = (&adj.gradient - &fwd.gradient).norm() / fwd.gradient.norm();
    println!(
        "{what}: H = {horizon}, P = {}, ‖g‖ = {:.4e}, adjoint vs forward {rel:.2e}",
        fwd.gradient.len(),
        fwd.gradient.norm()
    );
    assert!(rel < 1e-10, "{what}: adjoint vs forward {rel:e}");
    rel
}

#[test]
fn adjoint_gradient_equals_forward_through_analytic_blocks() {
    let ctrl = test_controller(None);
    gap(
        &test_dynamics(),
        &ctrl,
        &test_cost(),
        &test_x0(),
        25,
        "test dynamics",
    );
    let ctrl = trig_controller(None);
    let dynamics = gp_pendulum_dynamics(40, 3);
    gap(
        &dynamics,
        &ctrl,
        &test_cost(),
        &test_x0(),
        30,
        "GP with features",
    );
}

#[test]
fn adjoint_gradient_equals_forward_through_trained_pendulum_models() {
    let psi = super::model_tests::policy_params(17, 1.0);
    let ctrl = super::model_tests::controller(&psi);
    let c = super::model_tests::cost();
    let x0 = super::model_tests::x0();
    for method in [Method::Standard, Method::Integral, Method::Derivative] {
        let model = super::model_tests::trained(method);
        gap(model, &ctrl, &c, &x0, 40, method.name());
    }
    for method in [Method::Standard, Method::Integral] {
        let model = super::model_tests::trained_sparse(method);
        gap(
            model,
            &ctrl,
            &c,
            &x0,
            40,
            &format!("{} (FITC)", method.name()),
        );
    }
}

#[test]
fn adjoint_gradient_equals_forward_through_trained_unicycle_models() {
    use super::unicycle_tests::{test_params, trained_model, unicycle, unicycle_controller};
    use crate::experiment::learning_cost;
    let system = unicycle();
    let cost = learning_cost(system.as_ref()).unwrap();
    let x0 = Gaussian {
        mean: system.initial_mean(),
        cov: system.initial_covariance(),
    };
    let p0: DVector<f64> = test_params();
    for method in ["standard", "integral"] {
        let model = trained_model(method);
        let ctrl = unicycle_controller(&p0);
        gap(&model, &ctrl, &cost, &x0, 15, method);
    }
}
