//! The adjoint dJ/dψ (`Propagator::value_and_gradient`) against the
//! forward accumulation it replaced (`Propagator::value_and_gradient_forward`,
//! kept test-only as the reference) through the trained pendulum models of
//! each method (full and FITC) and the trained unicycle models (10 states,
//! 2 actions, the linear policy); the analytic blocks' cases stay in
//! `core::propagate`'s `adjoint_tests`, whose comparison ([`gap`]) these use.
//!
//! Tolerance: ‖g_adj − g_fwd‖ / ‖g_fwd‖ < 1e-10. Both sum the same
//! products in a different order, so they differ by rounding only
//! (measured ≤ 1e-13); a wrong pullback of any block shows as O(1).

use nalgebra::DVector;

use crate::core::moments::Gaussian;
use crate::core::propagate::adjoint_tests::gap;
use crate::core::relations::Method;

#[test]
fn adjoint_gradient_equals_forward_through_trained_pendulum_models() {
    let psi = super::propagate_model::policy_params(17, 1.0);
    let ctrl = super::propagate_model::controller(&psi);
    let c = super::propagate_model::cost();
    let x0 = super::propagate_model::x0();
    for method in [Method::Standard, Method::Integral, Method::Derivative] {
        let model = super::propagate_model::trained(method);
        gap(model, &ctrl, &c, &x0, 40, method.name());
    }
    for method in [Method::Standard, Method::Integral] {
        let model = super::propagate_model::trained_sparse(method);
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
    use super::propagate_unicycle::{test_params, trained_model, unicycle, unicycle_controller};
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
