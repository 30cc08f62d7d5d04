//! Unicycle-sized checks of the forward-mode tangent paths (10 states,
//! 2 actions, GP input A = 12, the linear sine-saturated policy on the raw
//! state, the saturating cost with two angles through sin/cos): the paths
//! that push only the needed directions through the dynamics model, the
//! controller and the cost's `Chain`/`Augment` composites.
//!
//! References: central finite differences of J(ψ) (MATH.md §6, relative
//! error < 1e-5) and of one step in ψ, and — for the tangent overrides —
//! the full-Jacobian route they replace (`moments_with_jacobians` /
//! `moments_with_param_jacobians` contracted with the same directions),
//! which the blocks' own finite-difference tests cover.

use nalgebra::{DMatrix, DVector};

use crate::core::data::Transitions;
use crate::core::dynamics::{DynamicsModel, TrainOptions};
use crate::core::moments::testing::{random_spd, random_vector, rel_err, rng};
use crate::core::moments::{Gaussian, GaussianBlock, ParametricBlock, Tangents};
use crate::core::optimize::Budget;
use crate::core::propagate::*;
use crate::core::relations::Kappa;
use crate::core::relations::Relation;
use crate::experiment::{controller, learning_cost, model_spec};
use crate::sim::{self, System, Variant};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Central differences of J(ψ) over all parameters.
fn fd_value_gradient(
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

pub(super) fn unicycle() -> Box<dyn System> {
    sim::by_name("unicycle", Variant::Paper).unwrap()
}

/// A model of `method` trained (short budget) on 30 transitions of random
/// unicycle rollouts.
pub(super) fn trained_model(method: &str) -> DynamicsModel {
    let system = unicycle();
    let mut r = ChaCha8Rng::seed_from_u64(7);
    let mut data = Transitions::empty(10, 2);
    for _ in 0..3 {
        let ro = sim::random_rollout(system.as_ref(), 10, &mut r).unwrap();
        data.extend(&ro.transitions().unwrap()).unwrap();
    }
    let spec = model_spec(
        system.as_ref(),
        crate::core::relations::Method::from_name(method).unwrap(),
        Kappa::Learned,
        &Relation::Trapezoid,
    )
    .unwrap();
    let opts = TrainOptions {
        budget: Budget {
            max_line_searches: 8,
            max_evaluations: 16,
            ..Budget::default()
        },
        sparse: None,
        ..TrainOptions::default()
    };
    DynamicsModel::train(spec, &data, &opts).unwrap()
}

/// The unicycle controller (linear policy, sine saturation) with ψ set.
pub(super) fn unicycle_controller(p: &DVector<f64>) -> Controller {
    let mut c = controller(unicycle().as_ref(), None, 3).unwrap();
    c.set_params(p).unwrap();
    c
}

/// ψ with W entries large enough that the actions respond to the state.
pub(super) fn test_params() -> DVector<f64> {
    let mut r = rng(5);
    let mut p = random_vector(&mut r, 22, 0.3);
    for i in 20..22 {
        p[i] = 0.05 * (i as f64 - 20.5);
    }
    p
}

// Reference: central differences of J(ψ) over all 22 parameters of the
// unicycle's linear policy, H = 5, through trained standard and integral
// models (MATH.md §6: relative error < 1e-5). This runs the whole tangent
// path: controller, dynamics model and cost with P directions only.
#[test]
fn unicycle_value_gradient_matches_central_differences() {
    let system = unicycle();
    let cost = learning_cost(system.as_ref()).unwrap();
    let x0 = Gaussian {
        mean: system.initial_mean(),
        cov: system.initial_covariance(),
    };
    let p0 = test_params();
    let h_steps = 5;
    for method in ["standard", "integral"] {
        let model = trained_model(method);
        let ctrl = unicycle_controller(&p0);
        let vg = Propagator::new(&model, &ctrl, Some(&cost))
            .unwrap()
            .value_and_gradient(&x0, h_steps)
            .unwrap();
        let value = |p: &DVector<f64>| {
            let c = unicycle_controller(p);
            Propagator::new(&model, &c, Some(&cost))
                .unwrap()
                .value(&x0, h_steps)
                .unwrap()
        };
        assert!((value(&p0) - vg.value).abs() < 1e-12, "{method}");
        let fd = fd_value_gradient(&value, &p0, 1e-5);
        let err = rel_err(
            &DMatrix::from_column_slice(fd.len(), 1, fd.as_slice()),
            &DMatrix::from_column_slice(fd.len(), 1, vg.gradient.as_slice()),
        );
        assert!(
            err < 1e-5,
            "{method}: relative error {err:e}: {fd} vs {}",
            vg.gradient
        );
        assert!(vg.gradient.amax() > 1e-6, "{method}: gradient all but zero");
    }
}

// Reference: central differences of one step (from a correlated state) in
// ψ, and the input Jacobians of `step_with_jacobians` against the block
// route (full model Jacobians contracted with the joint's tangents), on the
// integral model (reconstruction included).
#[test]
fn unicycle_step_jacobians_match_finite_differences() {
    let model = trained_model("integral");
    let p0 = test_params();
    let ctrl = unicycle_controller(&p0);
    let mut r = rng(9);
    let x = Gaussian {
        mean: random_vector(&mut r, 10, 0.05),
        cov: random_spd(&mut r, 10, 1e-3),
    };
    let prop = Propagator::new(&model, &ctrl, None).unwrap();
    let (pred, j) = prop.step_with_jacobians(&x).unwrap();
    let plain = prop.step(&x).unwrap();
    assert!((&pred.next.mean - &plain.next.mean).amax() < 1e-12);
    assert!((&pred.next.cov - &plain.next.cov).amax() < 1e-12);
    let h = 1e-5;
    let mut fd_m = DMatrix::zeros(10, 22);
    let mut fd_s = DMatrix::zeros(100, 22);
    for k in 0..22 {
        let mut pp = p0.clone();
        pp[k] += h;
        let cp = unicycle_controller(&pp);
        let up = Propagator::new(&model, &cp, None)
            .unwrap()
            .step(&x)
            .unwrap()
            .next;
        pp[k] -= 2.0 * h;
        let cm = unicycle_controller(&pp);
        let dn = Propagator::new(&model, &cm, None)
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

    // The same step through the old route: every block's full Jacobians
    // contracted with the chain rule by hand.
    let (d, u, pn) = (10, 2, 22);
    let off = d + d * d;
    let (mu, sigma) = Dv::seed_input(&x.mean, &x.cov, off + pn);
    let (cm, cj, cpj) = ctrl.moments_with_param_jacobians(&x.mean, &x.cov).unwrap();
    let contract = |jm: &DMatrix<f64>, js: &DMatrix<f64>, jp: &DMatrix<f64>| {
        let mut out = jm * &mu.d + js * &sigma.d;
        let mut c = out.columns_mut(off, pn);
        c += jp;
        out
    };
    let mu_u = Dv {
        v: DMatrix::from_column_slice(u, 1, cm.mean.as_slice()),
        d: contract(&cj.dmean_dm, &cj.dmean_ds, &cpj.dmean_dp),
    };
    let mut s_u = Dv {
        v: cm.cov.clone(),
        d: contract(&cj.dcov_dm, &cj.dcov_ds, &cpj.dcov_dp),
    };
    s_u.symmetrise();
    let c_u = Dv {
        v: cm.io.clone(),
        d: contract(&cj.dio_dm, &cj.dio_ds, &cpj.dio_dp),
    };
    let sxu = sigma.mul(&c_u);
    let sux = sxu.transpose();
    let m_joint = Dv::grid(&[&[&mu], &[&mu_u]]);
    let s_joint = Dv::grid(&[&[&sigma, &sxu], &[&sux, &s_u]]);
    let (_, mj) = model
        .moments_with_jacobians(&m_joint.vector(), &s_joint.v)
        .unwrap();
    let mut cov_d = &mj.dcov_dm * &m_joint.d + &mj.dcov_ds * &s_joint.d;
    let mean_d = &mj.dmean_dm * &m_joint.d + &mj.dmean_ds * &s_joint.d;
    let mut cov = Dv {
        v: pred.next.cov.clone(),
        d: cov_d.clone(),
    };
    cov.symmetrise();
    cov_d = cov.d;
    let check = |an: &DMatrix<f64>, old: DMatrix<f64>, what: &str| {
        let err = (an - &old).amax() / old.amax().max(1e-12);
        assert!(err < 1e-10, "{what}: {err:e}");
    };
    check(&j.dmean_dmean, mean_d.columns(0, d).into_owned(), "dμ'/dμ");
    check(
        &j.dmean_dcov,
        mean_d.columns(d, d * d).into_owned(),
        "dμ'/dΣ",
    );
    check(&j.dcov_dmean, cov_d.columns(0, d).into_owned(), "dΣ'/dμ");
    check(&j.dcov_dcov, cov_d.columns(d, d * d).into_owned(), "dΣ'/dΣ");
    check(
        &j.dmean_dparams,
        mean_d.columns(off, pn).into_owned(),
        "dμ'/dψ",
    );
    check(
        &j.dcov_dparams,
        cov_d.columns(off, pn).into_owned(),
        "dΣ'/dψ",
    );
}

/// max |a − b| / max(|b|, tiny) over the three tangent matrices.
fn tangent_gap(a: &Tangents, b: &Tangents, with_io: bool) -> f64 {
    let mut pairs = vec![(&a.dmean, &b.dmean), (&a.dcov, &b.dcov)];
    if with_io {
        pairs.push((&a.dio, &b.dio));
    }
    pairs
        .into_iter()
        .map(|(x, y)| (x - y).amax() / y.amax().max(1e-300))
        .fold(0.0, f64::max)
}

// Reference: the full-Jacobian route (`moments_with_jacobians` contracted
// with the same random directions, i.e. the trait's default, FD-tested in
// each block's own tests) for the overrides of `moments_with_tangents`:
// the dynamics models, the unicycle cost (Chain of Augment, LinearMap,
// saturating Gaussian) and the controller; and of
// `moments_with_param_tangents` for the controller.
#[test]
fn tangent_overrides_agree_with_contracted_jacobians() {
    let system = unicycle();
    let cost = learning_cost(system.as_ref()).unwrap();
    let ctrl = unicycle_controller(&test_params());
    let mut r = rng(11);
    let k = 7;
    let dirs = |r: &mut ChaCha8Rng, a: usize| {
        (
            DMatrix::from_fn(a, k, |_, _| random_vector(r, 1, 1.0)[0]),
            DMatrix::from_fn(a * a, k, |_, _| random_vector(r, 1, 1.0)[0]),
        )
    };
    let blocks: Vec<(&str, Box<dyn GaussianBlock>)> = vec![
        ("standard model", Box::new(trained_model("standard"))),
        ("integral model", Box::new(trained_model("integral"))),
    ];
    for (name, b) in &blocks {
        let a = b.input_dim();
        let m = random_vector(&mut r, a, 0.1);
        let s = random_spd(&mut r, a, 0.01);
        let (dm, ds) = dirs(&mut r, a);
        let (mo, t) = b.moments_with_tangents(&m, &s, &dm, &ds, true).unwrap();
        let (mo2, j) = b.moments_with_jacobians(&m, &s).unwrap();
        let t2 = j.contract(&dm, &ds, true).unwrap();
        assert!((&mo.cov - &mo2.cov).amax() < 1e-14, "{name}");
        let gap = tangent_gap(&t, &t2, true);
        assert!(gap < 1e-11, "{name}: {gap:e}");
        let (_, t3) = b.moments_with_tangents(&m, &s, &dm, &ds, false).unwrap();
        assert!(tangent_gap(&t3, &t2, false) < 1e-11, "{name} without C");
    }
    let m = random_vector(&mut r, 10, 0.3);
    let s = random_spd(&mut r, 10, 0.05);
    let (dm, ds) = dirs(&mut r, 10);
    for (name, b) in [
        ("cost", &cost as &dyn GaussianBlock),
        ("controller", &ctrl as &dyn GaussianBlock),
    ] {
        let (mo, t) = b.moments_with_tangents(&m, &s, &dm, &ds, true).unwrap();
        let (mo2, j) = b.moments_with_jacobians(&m, &s).unwrap();
        let t2 = j.contract(&dm, &ds, true).unwrap();
        assert!((&mo.mean - &mo2.mean).amax() < 1e-14, "{name}");
        let gap = tangent_gap(&t, &t2, true);
        assert!(gap < 1e-11, "{name}: {gap:e}");
    }
    // Parameter directions at offset 3 of 3 + 22 + 2 directions.
    let kp = 27;
    let dm = DMatrix::from_fn(10, kp, |_, _| random_vector(&mut r, 1, 1.0)[0]);
    let ds = DMatrix::from_fn(100, kp, |_, _| random_vector(&mut r, 1, 1.0)[0]);
    let (_, t) = ctrl
        .moments_with_param_tangents(&m, &s, &dm, &ds, 3)
        .unwrap();
    let (_, j, pj) = ctrl.moments_with_param_jacobians(&m, &s).unwrap();
    let mut t2 = j.contract(&dm, &ds, true).unwrap();
    let mut c = t2.dmean.columns_mut(3, 22);
    c += &pj.dmean_dp;
    let mut c = t2.dcov.columns_mut(3, 22);
    c += &pj.dcov_dp;
    let mut c = t2.dio.columns_mut(3, 22);
    c += &pj.dio_dp;
    let gap = tangent_gap(&t, &t2, true);
    assert!(gap < 1e-11, "controller parameters: {gap:e}");
    assert!(
        ctrl.moments_with_param_tangents(
            &m,
            &s,
            &dm.columns(0, 20).into_owned(),
            &ds.columns(0, 20).into_owned(),
            3
        )
        .is_err()
    );
}
