//! Tests of the propagation's chain rule with the analytic blocks of
//! `test_blocks.rs`. References: central finite differences
//! (`core::moments::testing`), and the closed-form linear-Gaussian recursion
//! (for which moment matching is exact).

use nalgebra::{DMatrix, DVector};

use super::test_blocks::{
    LinPolicy, SinPolicy, gp_pendulum_dynamics, linear_feedback, sin, test_controller, test_cost,
    test_dynamics, test_x0, trig_controller,
};
use super::*;
use crate::core::moments::testing::{
    check_input_jacobians, check_param_jacobians, compare_input_jacobians, fd_input_jacobians,
    random_spd, random_vector, rel_err, rng,
};

/// Central differences of a parametric block's moments in ψ.
fn fd_params(
    block: &mut dyn ParametricBlock,
    m: &DVector<f64>,
    s: &DMatrix<f64>,
    h: f64,
) -> ParamJacobians {
    let p0 = block.params();
    let base = block.moments(m, s).unwrap();
    let (e, a, np) = (base.mean.len(), m.len(), p0.len());
    let mut fd = ParamJacobians {
        dmean_dp: DMatrix::zeros(e, np),
        dcov_dp: DMatrix::zeros(e * e, np),
        dio_dp: DMatrix::zeros(a * e, np),
    };
    for k in 0..np {
        let mut pp = p0.clone();
        pp[k] += h;
        block.set_params(&pp).unwrap();
        let up = block.moments(m, s).unwrap();
        pp[k] -= 2.0 * h;
        block.set_params(&pp).unwrap();
        let dn = block.moments(m, s).unwrap();
        fd.dmean_dp
            .set_column(k, &((&up.mean - &dn.mean) / (2.0 * h)));
        fd.dcov_dp.set_column(
            k,
            &DVector::from_column_slice(((&up.cov - &dn.cov) / (2.0 * h)).as_slice()),
        );
        fd.dio_dp.set_column(
            k,
            &DVector::from_column_slice(((&up.io - &dn.io) / (2.0 * h)).as_slice()),
        );
    }
    block.set_params(&p0).unwrap();
    fd
}

#[test]
fn analytic_test_blocks_match_finite_differences() {
    // Reference: central finite differences of each block's own moments.
    let mut r = rng(1);
    let m = random_vector(&mut r, 3, 0.7);
    let s = random_spd(&mut r, 3, 0.3);
    check_input_jacobians(&sin(&[0.4, -1.1, 0.7], 0.2, 1.3, 0.1), &m, &s, 1e-6);
    check_param_jacobians(
        &SinPolicy(sin(&[0.4, -1.1, 0.7], 0.2, 1.3, 0.0)),
        &m,
        &s,
        1e-6,
    );
    let lin = LinPolicy {
        w: DMatrix::from_row_slice(2, 3, &[0.3, -0.2, 0.5, 1.0, 0.1, -0.7]),
        b: DVector::from_column_slice(&[0.1, -0.4]),
    };
    check_input_jacobians(&lin, &m, &s, 1e-6);
    check_param_jacobians(&lin, &m, &s, 1e-6);
    check_input_jacobians(&test_dynamics(), &m, &s, 1e-6);
}

#[test]
fn passthrough_and_controller_jacobians_match_finite_differences() {
    // Reference: central finite differences of the composites' moments.
    let mut r = rng(2);
    let m = random_vector(&mut r, 3, 0.7);
    let s = random_spd(&mut r, 3, 0.3);
    let pass =
        WithPassthrough::new(vec![2, 0], Box::new(sin(&[0.4, -1.1, 0.7], 0.2, 1.3, 0.1))).unwrap();
    assert_eq!(pass.output_dim(), 3);
    check_input_jacobians(&pass, &m, &s, 1e-6);

    let x = test_x0();
    let mut c = test_controller(None);
    check_input_jacobians(&c, &x.mean, &x.cov, 1e-6);
    let (_, _, an) = c.moments_with_param_jacobians(&x.mean, &x.cov).unwrap();
    let fd = fd_params(&mut c, &x.mean, &x.cov, 1e-5);
    assert!(rel_err(&an.dmean_dp, &fd.dmean_dp) < 1e-6);
    assert!(rel_err(&an.dcov_dp, &fd.dcov_dp) < 1e-6);
    assert!(rel_err(&an.dio_dp, &fd.dio_dp) < 1e-6);
}

#[test]
fn passthrough_moments_are_the_joint_gaussian_blocks() {
    // Reference: the definition — kept inputs copy m and s, cross-covariance
    // with the inner output is (s C_f) restricted to the kept rows.
    let mut r = rng(3);
    let m = random_vector(&mut r, 3, 0.7);
    let s = random_spd(&mut r, 3, 0.3);
    let f = sin(&[0.4, -1.1, 0.7], 0.2, 1.3, 0.1);
    let inner = f.moments(&m, &s).unwrap();
    let out = WithPassthrough::new(vec![1], Box::new(f))
        .unwrap()
        .moments(&m, &s)
        .unwrap();
    assert_eq!(out.mean[0], m[1]);
    assert_eq!(out.mean[1], inner.mean[0]);
    assert_eq!(out.cov[(0, 0)], s[(1, 1)]);
    let cross = (&s * &inner.io)[(1, 0)];
    assert!((out.cov[(0, 1)] - cross).abs() < 1e-15);
    assert!((out.cov[(1, 0)] - cross).abs() < 1e-15);
    assert_eq!(out.io[(1, 0)], 1.0);
    assert_eq!(out.io[(0, 0)], 0.0);
}

#[test]
fn step_jacobians_match_finite_differences() {
    // Reference: central finite differences of `step` in μ, Σ (symmetric
    // perturbations) and ψ.
    let dyn_ = test_dynamics();
    let cost = test_cost();
    let ctrl = test_controller(None);
    let x = test_x0();
    let prop = Propagator::new(&dyn_, &ctrl, Some(&cost)).unwrap();
    let (_, j) = prop.step_with_jacobians(&x).unwrap();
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
    let fd = fd_input_jacobians(&as_moments, &x.mean, &x.cov, 1e-5);
    let an = InputJacobians {
        dmean_dm: j.dmean_dmean.clone(),
        dmean_ds: j.dmean_dcov.clone(),
        dcov_dm: j.dcov_dmean.clone(),
        dcov_ds: j.dcov_dcov.clone(),
        dio_dm: DMatrix::zeros(4, 2),
        dio_ds: DMatrix::zeros(4, 4),
    };
    compare_input_jacobians(&an, &fd, 2, 1e-6);

    let p0 = ctrl.params();
    let h = 1e-5;
    let mut fd_m = DMatrix::zeros(2, p0.len());
    let mut fd_s = DMatrix::zeros(4, p0.len());
    for k in 0..p0.len() {
        let mut pp = p0.clone();
        pp[k] += h;
        let cp = test_controller(Some(&pp));
        let up = Propagator::new(&dyn_, &cp, None)
            .unwrap()
            .step(&x)
            .unwrap()
            .next;
        pp[k] -= 2.0 * h;
        let cm = test_controller(Some(&pp));
        let dn = Propagator::new(&dyn_, &cm, None)
            .unwrap()
            .step(&x)
            .unwrap()
            .next;
        fd_m.set_column(k, &((&up.mean - &dn.mean) / (2.0 * h)));
        fd_s.set_column(
            k,
            &DVector::from_column_slice(((&up.cov - &dn.cov) / (2.0 * h)).as_slice()),
        );
    }
    assert!(rel_err(&j.dmean_dparams, &fd_m) < 1e-6, "dμ'/dψ");
    assert!(rel_err(&j.dcov_dparams, &fd_s) < 1e-6, "dΣ'/dψ");
}

/// Central differences of J(ψ) over all parameters.
pub(crate) fn fd_value_gradient(
    value: &dyn Fn(&DVector<f64>) -> f64,
    p0: &DVector<f64>,
    h: f64,
) -> DVector<f64> {
    DVector::from_fn(p0.len(), |k, _| {
        let mut pp = p0.clone();
        pp[k] += h;
        let up = value(&pp);
        pp[k] -= 2.0 * h;
        (up - value(&pp)) / (2.0 * h)
    })
}

#[test]
fn value_gradient_matches_central_differences() {
    // Reference: central differences of J(ψ) (MATH.md §6: relative < 1e-5).
    let dyn_ = test_dynamics();
    let cost = test_cost();
    let ctrl = test_controller(None);
    let x0 = test_x0();
    let h_steps = 25;
    let vg = Propagator::new(&dyn_, &ctrl, Some(&cost))
        .unwrap()
        .value_and_gradient(&x0, h_steps)
        .unwrap();
    let value = |p: &DVector<f64>| {
        let c = test_controller(Some(p));
        Propagator::new(&dyn_, &c, Some(&cost))
            .unwrap()
            .value(&x0, h_steps)
            .unwrap()
    };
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
    // The gradient path reports the same trajectory as the moments path.
    let traj = Propagator::new(&dyn_, &ctrl, Some(&cost))
        .unwrap()
        .trajectory(&x0, h_steps)
        .unwrap();
    assert_eq!(traj.states.len(), h_steps + 1);
    assert_eq!(traj.actions.len(), h_steps);
    for (a, b) in traj.states.iter().zip(&vg.trajectory.states) {
        assert!((&a.mean - &b.mean).norm() < 1e-12);
        assert!((&a.cov - &b.cov).norm() < 1e-12);
    }
    assert!((traj.cost_to_go() - vg.value).abs() < 1e-12);
    assert!(traj.cost_to_go_std_bound() > 0.0);
}

#[test]
fn linear_gaussian_propagation_is_exact() {
    // Reference: the closed-form recursion for x' = G_x x + G_u u,
    // u = W x + b: μ' = (G_x + G_u W) μ + G_u b, Σ' = A Σ Aᵀ, A = G_x + G_u W.
    let (dyn_, ctrl, w, b) = linear_feedback();
    let x0 = test_x0();
    let traj = Propagator::new(&dyn_, &ctrl, None)
        .unwrap()
        .trajectory(&x0, 30)
        .unwrap();
    let gx = dyn_.g.columns(0, 2).into_owned();
    let gu = dyn_.g.columns(2, 1).into_owned();
    let a = &gx + &gu * &w;
    let (mut mu, mut sig) = (x0.mean.clone(), x0.cov.clone());
    for t in 1..=30 {
        mu = &a * &mu + &gu * &b;
        sig = &a * &sig * a.transpose();
        assert!((&traj.states[t].mean - &mu).norm() < 1e-12);
        assert!((&traj.states[t].cov - &sig).norm() < 1e-12);
    }
    assert!(traj.cost_mean.is_empty());

    // Open loop with the actions' own uncertainty: Σ' = G_x Σ G_xᵀ + G_u S_u G_uᵀ.
    let acts: Vec<Gaussian> = (0..5)
        .map(|t| Gaussian {
            mean: DVector::from_element(1, 0.1 * t as f64),
            cov: DMatrix::from_element(1, 1, 0.04),
        })
        .collect();
    let ol = predict_open_loop(&dyn_, &x0, &acts, None).unwrap();
    let (mut mu, mut sig) = (x0.mean.clone(), x0.cov.clone());
    for (t, act) in acts.iter().enumerate() {
        mu = &gx * &mu + &gu * &act.mean;
        sig = &gx * &sig * gx.transpose() + &gu * &act.cov * gu.transpose();
        assert!((&ol.states[t + 1].mean - &mu).norm() < 1e-12);
        assert!((&ol.states[t + 1].cov - &sig).norm() < 1e-12);
    }
}

#[test]
fn bad_shapes_and_values_are_errors() {
    let dyn_ = test_dynamics();
    let ctrl = test_controller(None);
    let wrong_cost = sin(&[1.0, 0.0, 0.0], 0.0, 1.0, 0.0);
    assert!(Propagator::new(&dyn_, &ctrl, Some(&wrong_cost)).is_err());
    let prop = Propagator::new(&dyn_, &ctrl, None).unwrap();
    assert!(prop.value(&test_x0(), 3).is_err(), "value needs a cost");
    let mut x = test_x0();
    x.mean[0] = f64::NAN;
    assert!(matches!(prop.step(&x), Err(CoreError::NonFinite { .. })));
}

#[test]
fn gp_dynamics_block_matches_finite_differences() {
    // Reference: central finite differences of the test GP model's moments.
    let dynamics = gp_pendulum_dynamics(25, 7);
    let mut r = rng(8);
    let m = random_vector(&mut r, 3, 0.5);
    let s = random_spd(&mut r, 3, 0.05);
    check_input_jacobians(&dynamics, &m, &s, 1e-5);
}

#[test]
fn gp_value_gradient_matches_central_differences() {
    // Reference: central differences of J(ψ), MATH.md §6 (relative < 1e-5),
    // through a standard GP model, the library's angle features and sine
    // saturation.
    let dynamics = gp_pendulum_dynamics(40, 3);
    let cost = test_cost();
    let ctrl = trig_controller(None);
    let x0 = test_x0();
    let h_steps = 30;
    let vg = Propagator::new(&dynamics, &ctrl, Some(&cost))
        .unwrap()
        .value_and_gradient(&x0, h_steps)
        .unwrap();
    let value = |p: &DVector<f64>| {
        let c = trig_controller(Some(p));
        Propagator::new(&dynamics, &c, Some(&cost))
            .unwrap()
            .value(&x0, h_steps)
            .unwrap()
    };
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
}

#[test]
fn gp_propagation_matches_monte_carlo_rollouts() {
    // Reference: 20 000 Monte Carlo rollouts through the same GP (posterior
    // mean plus a latent sample of its posterior variance each step) and the
    // same policy applied to each sampled state. Moment matching is exact per
    // block but approximates [x; u] as Gaussian, so the stated tolerance is
    // 4 standard errors plus 5 % of the state's standard deviation for the
    // means, and 10 % for the standard deviations, over 4 steps.
    use rand::Rng;
    use rand_distr::StandardNormal;
    let dynamics = gp_pendulum_dynamics(40, 3);
    let ctrl = trig_controller(None);
    let x0 = test_x0();
    let steps = 4;
    let traj = Propagator::new(&dynamics, &ctrl, None)
        .unwrap()
        .trajectory(&x0, steps)
        .unwrap();
    let gp = dynamics.gp.gp();
    let n = 20_000;
    let mut r = rng(21);
    let l0 = x0.cov.clone().cholesky().unwrap().l();
    let mut xs: Vec<DVector<f64>> = (0..n)
        .map(|_| &x0.mean + &l0 * random_vector(&mut r, 2, 1.0))
        .collect();
    for t in 1..=steps {
        let mut z = DMatrix::zeros(n, 4);
        for (i, x) in xs.iter().enumerate() {
            let u = ctrl.act(x).unwrap()[0];
            z.row_mut(i)
                .copy_from_slice(&[x[0], u, x[1].sin(), x[1].cos()]);
        }
        let (mean, var) = gp.predict(&z).unwrap();
        for (i, x) in xs.iter_mut().enumerate() {
            for e in 0..2 {
                let eps: f64 = r.sample(StandardNormal);
                x[e] += mean[(i, e)] + var[(i, e)].sqrt() * eps;
            }
        }
        let mc_mean = xs.iter().fold(DVector::zeros(2), |a, x| a + x) / n as f64;
        let mc_cov = xs.iter().fold(DMatrix::zeros(2, 2), |a, x| {
            let d = x - &mc_mean;
            a + &d * d.transpose()
        }) / (n - 1) as f64;
        let pred = &traj.states[t];
        for e in 0..2 {
            let sd = mc_cov[(e, e)].sqrt();
            let se = sd / (n as f64).sqrt();
            let dm = (pred.mean[e] - mc_mean[e]).abs();
            assert!(
                dm < 4.0 * se + 0.05 * sd,
                "step {t} mean {e}: {} vs {}",
                pred.mean[e],
                mc_mean[e]
            );
            let ps = pred.cov[(e, e)].sqrt();
            assert!((ps - sd).abs() < 0.1 * sd, "step {t} std {e}: {ps} vs {sd}");
        }
    }
}

#[test]
fn controller_on_the_joint_equals_the_controller_on_the_state() {
    // Reference: the controller as a block x → u with its own features.
    // Given v = [x; t] built from the same x ~ N(μ, Σ) (t over a layout with
    // the angle), `act_on_joint` must return the same action moments and
    // cov(x, u) = Σ C; cov(t, u) is S_v[t, p] C_pu, the chained value.
    let x = test_x0();
    let layout = AugmentedLayout::new(2, 1, &[1]).unwrap();
    let t = layout.trig().unwrap().unwrap();
    let v = t.augment(&x.mean, &x.cov).unwrap();
    for ctrl in [trig_controller(None), test_controller(None)] {
        let (mu, su, svu) = ctrl
            .act_on_joint(
                &layout,
                &Dv::column(&v.mean, DMatrix::zeros(4, 0)),
                &Dv::constant(v.cov.clone(), 0),
                None,
                None,
            )
            .unwrap();
        let mo = ctrl.moments(&x.mean, &x.cov).unwrap();
        assert!((&mu.vector() - &mo.mean).amax() < 1e-14);
        assert!((&su.v - &mo.cov).amax() < 1e-14);
        let sxu = &x.cov * &mo.io;
        assert!((svu.v.rows(0, 2) - &sxu).amax() < 1e-14);
        assert_eq!(svu.v.nrows(), 4);
    }
    // A layout without the controller's angle is an error, not a panic.
    let bare = AugmentedLayout::new(2, 1, &[]).unwrap();
    let r = trig_controller(None).act_on_joint(
        &bare,
        &Dv::column(&x.mean, DMatrix::zeros(2, 0)),
        &Dv::constant(x.cov.clone(), 0),
        None,
        None,
    );
    assert!(r.is_err());
}
