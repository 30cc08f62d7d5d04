//! The adjoint dJ/dψ ([`Propagator::value_and_gradient`]) against the
//! forward accumulation it replaced ([`Propagator::value_and_gradient_forward`],
//! kept test-only as the reference): the same J, trajectory and gradient to
//! round-off, through every kind of dynamics the propagation serves — the
//! analytic test blocks (the [`crate::core::dynamics::Dynamics`] default
//! pullback through an explicit Jacobian) and a GP model with features here;
//! the trained pendulum models of each method (full and FITC) and the
//! trained unicycle models (10 states, 2 actions, the linear policy) in the
//! experiment layer's `core_tests::propagate_adjoint`, which trains them on
//! the built-in systems through [`gap`].
//!
//! Tolerance: ‖g_adj − g_fwd‖ / ‖g_fwd‖ < 1e-10. Both sum the same
//! products in a different order, so they differ by rounding only
//! (measured ≤ 1e-13); a wrong pullback of any block shows as O(1).

use super::test_blocks::{
    gp_pendulum_dynamics, test_controller, test_cost, test_dynamics, test_x0, trig_controller,
};
use super::*;
use crate::core::moments::GaussianBlock;

/// Compares the two paths at one (dynamics, controller, cost, x_0, H);
/// returns the relative gradient gap.
pub(crate) fn gap(
    dynamics: &dyn Dynamics,
    ctrl: &Controller,
    cost: &dyn GaussianBlock,
    x0: &Gaussian,
    horizon: usize,
    what: &str,
) -> f64 {
    let prop = Propagator::new(dynamics, ctrl, Some(cost)).unwrap();
    gap_of(&prop, x0, horizon, what)
}

/// [`gap`] for a propagator as built (e.g. with policy-input noise).
pub(crate) fn gap_of(prop: &Propagator<'_>, x0: &Gaussian, horizon: usize, what: &str) -> f64 {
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
