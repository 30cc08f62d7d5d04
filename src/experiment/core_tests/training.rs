//! Training a [`DynamicsModel`] (`core::dynamics::training`) on transitions
//! simulated from the built-in pendulums: held-out accuracy of each method,
//! sparse against full models, cancellation, Σ_κ choices, relation
//! diagnostics, warnings and learned laws.

use nalgebra::{DMatrix, DVector};

use crate::core::CoreError;
use crate::core::data::Transitions;
use crate::core::dynamics::model::{diagnose_relations, fit_relations, gp_inputs};
use crate::core::dynamics::{DynamicsModel, TrainOptions, TrainingMetrics};
use crate::core::gp::sparse::SparseOptions;
use crate::core::moments::testing::rng;
use crate::core::optimize::Budget;
use crate::core::relations::{Kappa, ModelSpec};
use crate::core::relations::{Method, PositionVelocityPair, Relation};
use crate::sim::pendulum::{Pendulum, PendulumParams};
use crate::sim::random_rollout;

/// `rollouts` random-torque rollouts of `steps` transitions each from the
/// paper's pendulum (Dormand–Prince, Δt = 0.1 s, measurement noise std
/// 0.01); shared with the propagation's model tests (`propagate_model`).
pub(crate) fn pendulum_data(rollouts: usize, steps: usize, seed: u64) -> Transitions {
    let sys = Pendulum::new(PendulumParams::paper()).unwrap();
    let mut r = rng(seed);
    let mut all = Transitions::empty(2, 1);
    for _ in 0..rollouts {
        let ro = random_rollout(&sys, steps, &mut r).unwrap();
        all.extend(&ro.transitions().unwrap()).unwrap();
    }
    all
}

/// Transitions of a pendulum-like `system` (state [θ̇, θ]) that swing
/// it hard: `random` rollouts of uniformly random torques, then
/// `pumped` rollouts of u = u_max sign(θ̇) perturbed by uniform noise of
/// half the bound (energy pumping: large swings and full turns, the
/// data of later learning iterations), `steps` transitions each.
pub(crate) fn swing_data(
    system: &dyn crate::sim::System,
    random: usize,
    pumped: usize,
    steps: usize,
    seed: u64,
) -> Transitions {
    use rand::Rng;
    let mut r = rng(seed);
    let mut all = Transitions::empty(2, 1);
    for _ in 0..random {
        let ro = random_rollout(system, steps, &mut r).unwrap();
        all.extend(&ro.transitions().unwrap()).unwrap();
    }
    let umax = system.action_bounds()[0];
    let mut noise = rng(seed + 1000);
    for _ in 0..pumped {
        let mut pump = |y: &nalgebra::DVector<f64>| {
            let s = if y[0] >= 0.0 { 1.0 } else { -1.0 };
            let u = umax * s + noise.random_range(-0.5 * umax..0.5 * umax);
            nalgebra::DVector::from_element(1, u)
        };
        let ro = crate::sim::rollout(system, &mut pump, steps, &mut r).unwrap();
        all.extend(&ro.transitions().unwrap()).unwrap();
    }
    all
}

/// The pendulum spec of `method` with Δt of `system`'s and `relation`.
fn spec_with(method: Method, dt: f64, relation: Relation) -> ModelSpec {
    let mut s = spec(method);
    s.dt = dt;
    s.relations = vec![relation];
    s
}

/// x = [θ̇, θ], θ an angle, (position θ = 1, velocity θ̇ = 0) a pair.
pub(crate) fn spec(method: Method) -> ModelSpec {
    let pair = PositionVelocityPair {
        position: 1,
        velocity: 0,
    };
    match method {
        Method::Standard => ModelSpec::standard(2, 1, 0.1, vec![1]),
        m => ModelSpec::with_pairs(m, 2, 1, 0.1, vec![1], vec![pair]),
    }
}

/// Held-out one-step metrics: mean negative log predictive density of
/// the observed next state (2-D Gaussian, observation noise included)
/// and RMSE of the predicted mean per state.
fn held_out(model: &DynamicsModel, test: &Transitions) -> (f64, [f64; 2]) {
    let mut nlpd = 0.0;
    let mut se = [0.0; 2];
    for t in 0..test.len() {
        let x: Vec<f64> = test.states.row(t).iter().copied().collect();
        let u: Vec<f64> = test.actions.row(t).iter().copied().collect();
        let g = model.predict_point_observed(&x, &u).unwrap();
        let y = test.next_states.row(t).transpose();
        let r = &y - &g.mean;
        let ch = g.cov.clone().cholesky().unwrap();
        let logdet: f64 = ch.l().diagonal().iter().map(|v| 2.0 * v.ln()).sum();
        nlpd += 0.5 * (r.dot(&ch.solve(&r)) + logdet + 2.0 * (2.0 * std::f64::consts::PI).ln());
        for i in 0..2 {
            se[i] += r[i] * r[i];
        }
    }
    let n = test.len() as f64;
    (nlpd / n, [(se[0] / n).sqrt(), (se[1] / n).sqrt()])
}

// Reference: data simulated from the paper's pendulum (crate::sim,
// Dormand–Prince, Δt = 0.1 s, measurement noise std 0.01) under random
// torques. The relation Δθ = Δt θ̇ + (Δt/2) Δθ̇ holds to O(Δt³), so the
// learned σ_κ must be far below the spread of Δθ, and the integral
// model's held-out one-step predictions must match about as well as the
// standard model's: NLPD within 1 nat per transition, RMSE within 1.5×
// per state. Derivative reconstruction is reported, not required to
// match (the paper finds it fragile).
#[test]
fn pendulum_integral_matches_standard_on_held_out_transitions() {
    let train = pendulum_data(4, 40, 7);
    let test = pendulum_data(2, 40, 8);
    let opts = TrainOptions::default();
    let dtheta = train.deltas().column(1).into_owned();
    let mean = dtheta.mean();
    let spread = (dtheta.map(|v| (v - mean).powi(2)).sum() / dtheta.len() as f64).sqrt();
    let mut rows = Vec::new();
    for method in [Method::Standard, Method::Integral, Method::Derivative] {
        let model = DynamicsModel::train(spec(method), &train, &opts).unwrap();
        let (nlpd, rmse) = held_out(&model, &test);
        if let Some(p) = model.metrics().pairs.first() {
            println!(
                "{:<10} sigma_kappa {:.3e}  sigma_p {:.3e}  sigma_v {:.3e}  (std dtheta {:.3e})",
                method.name(),
                p.sigma_kappa,
                p.sigma_p,
                p.sigma_v,
                spread
            );
        }
        println!(
            "{:<10} held-out NLPD {nlpd:8.3}  RMSE thetadot {:.4e}  theta {:.4e}",
            method.name(),
            rmse[0],
            rmse[1]
        );
        rows.push((method, nlpd, rmse, model));
    }
    let (_, nlpd_s, rmse_s, _) = &rows[0];
    let (_, nlpd_i, rmse_i, integral) = &rows[1];
    let sk = integral.metrics().pairs[0].sigma_kappa;
    assert!(sk < 0.05 * spread, "sigma_kappa {sk} vs spread {spread}");
    assert!(
        nlpd_i < &(nlpd_s + 1.0),
        "NLPD integral {nlpd_i} vs standard {nlpd_s}"
    );
    for i in 0..2 {
        assert!(
            rmse_i[i] < 1.5 * rmse_s[i],
            "RMSE state {i}: {} vs {}",
            rmse_i[i],
            rmse_s[i]
        );
    }
}

// Reference: the full model. FITC with every training input as an
// inducing input (M = n, Snelson & Ghahramani 2006) is the full GP, and a
// subset of all n transitions trains the same hyperparameters, so the
// sparse model must predict what the full one does; with M < n it must
// stay close on held-out transitions (NLPD within 0.5 nat) while its
// support is the M inducing inputs.
#[test]
fn sparse_models_reproduce_the_full_model_at_m_equal_n() {
    let train = pendulum_data(2, 40, 11);
    let test = pendulum_data(1, 40, 12);
    let n = train.len();
    for method in [Method::Standard, Method::Integral] {
        let full = DynamicsModel::train(spec(method), &train, &TrainOptions::default()).unwrap();
        let all = TrainOptions {
            sparse: Some(SparseOptions {
                threshold: n - 1,
                inducing: n,
                subset: n,
                ..SparseOptions::default()
            }),
            ..TrainOptions::default()
        };
        let sparse = DynamicsModel::train(spec(method), &train, &all).unwrap();
        assert!(sparse.metrics().sparse && !full.metrics().sparse);
        for t in 0..test.len() {
            let x: Vec<f64> = test.states.row(t).iter().copied().collect();
            let u: Vec<f64> = test.actions.row(t).iter().copied().collect();
            let (a, b) = (
                full.predict_point(&x, &u).unwrap(),
                sparse.predict_point(&x, &u).unwrap(),
            );
            assert!((&a.mean - &b.mean).amax() < 1e-6, "{method:?} mean");
            let dc = (&a.cov - &b.cov).amax();
            // Point prediction forms α² − k*ᵀ inv_k k*, which cancels
            // about three digits here (α² ≫ the predictive variance),
            // and FITC's inv_k carries the ridge 1e-9·α² on K_mm
            // (`gp::sparse::FITC_RIDGE`): compare at 1e-3 of the variance.
            assert!(
                dc < 1e-3 * a.cov.amax(),
                "{method:?} cov {dc:e} vs {:e}",
                a.cov.amax()
            );
        }
        let few = TrainOptions {
            sparse: Some(SparseOptions {
                threshold: 10,
                inducing: 30,
                subset: 50,
                ..SparseOptions::default()
            }),
            ..TrainOptions::default()
        };
        let small = DynamicsModel::train(spec(method), &train, &few).unwrap();
        assert_eq!(small.gp().n_support(), 30);
        // Optimised inducing inputs move away from the seeded ones.
        let mut opt = few.clone();
        if let Some(sp) = opt.sparse.as_mut() {
            sp.optimise_inducing = true;
            sp.inducing_iterations = 10;
        }
        let moved = DynamicsModel::train(spec(method), &train, &opt).unwrap();
        assert_eq!(moved.gp().n_support(), 30);
        assert!((&moved.gp().support - &small.gp().support).amax() > 1e-6);
        let (nlpd_full, _) = held_out(&full, &test);
        let (nlpd_sparse, _) = held_out(&small, &test);
        println!("{method:?}: held-out NLPD full {nlpd_full:.3}, FITC M = 30 {nlpd_sparse:.3}");
        assert!(
            nlpd_sparse < nlpd_full + 0.5,
            "{nlpd_sparse} vs {nlpd_full}"
        );
    }
}

// A raised cancel flag stops training of both kinds of objective.
#[test]
fn cancellation_is_reported() {
    let train = pendulum_data(1, 20, 10);
    let opts = TrainOptions::default();
    for method in [Method::Standard, Method::Integral] {
        let r = DynamicsModel::train_with_cancel(spec(method), &train, &opts, &|| true);
        assert!(matches!(r, Err(CoreError::Cancelled)), "{method:?}: {r:?}");
    }
}

// Kappa choices: inflated = factor × learned; fixed = the user's value.
#[test]
fn kappa_choices_are_applied() {
    let train = pendulum_data(2, 30, 9);
    let opts = TrainOptions::default();
    let mut s = spec(Method::Integral);
    s.kappa = vec![Kappa::Factor(10.0)];
    let inflated = DynamicsModel::train(s, &train, &opts).unwrap();
    let p = &inflated.metrics().pairs[0];
    assert!((inflated.kappa_var()[0] - 10.0 * p.sigma_kappa.powi(2)).abs() < 1e-15);
    let mut s = spec(Method::Integral);
    s.kappa = vec![Kappa::Variance(1e-8)];
    let fixed = DynamicsModel::train(s, &train, &opts).unwrap();
    assert_eq!(fixed.kappa_var()[0], 1e-8);
}

fn show_metrics(label: &str, m: &TrainingMetrics) {
    for d in &m.relations {
        println!(
            "{label:<40} n {:4} resid mean {:+.2e} std {:.2e}  explained {:.3} adj {:+.3}  sk {:.2e} rel {:.3}  law {:?} refit {:?} q {:?}  warn {}",
            d.n,
            d.residual_mean,
            d.residual_std,
            d.explained,
            d.explained_adjusted,
            d.sigma_kappa,
            d.sigma_kappa_relative,
            d.law_residual_rms,
            d.learned_residual_rms,
            d.learned_improvement,
            d.warnings.len()
        );
    }
    for (k, f) in &m.learned {
        println!(
            "{label:<40} pair {k}: {:?} = {:?} ± {:?}",
            f.terms, f.coefficients, f.std_errors
        );
    }
}

#[test]
#[ignore]
fn survey_relation_diagnostics() {
    use crate::sim::pendulum_euler::PendulumEuler;
    let paper = Pendulum::new(PendulumParams::paper()).unwrap();
    let euler = PendulumEuler::default();
    for seed in [3, 4] {
        for (name, sys, dt) in [
            ("paper", &paper as &dyn crate::sim::System, 0.1),
            ("euler", &euler as &dyn crate::sim::System, 0.05),
        ] {
            for (random, pumped, steps) in [
                (1, 0, 40),
                (1, 0, 100),
                (3, 0, 100),
                (1, 1, 100),
                (1, 2, 100),
                (2, 6, 100),
            ] {
                let data = swing_data(sys, random, pumped, steps, seed);
                for rel in [
                    Relation::Trapezoid,
                    Relation::SemiImplicitEuler,
                    Relation::from_name("learned").unwrap(),
                ] {
                    for method in [Method::Integral, Method::Derivative] {
                        let label = format!(
                            "{name} s{seed} r{random} p{pumped} x{steps} {} {}",
                            rel.name(),
                            method.name()
                        );
                        let spec = spec_with(method, dt, rel.clone());
                        let asked = spec.validate().unwrap();
                        let (spec, learned) = fit_relations(&spec, &data).unwrap();
                        let st = spec.validate().unwrap();
                        let z = gp_inputs(&st, &data);
                        let d = diagnose_relations(&asked, &st, &data, &z, &[0.0]);
                        let m = TrainingMetrics {
                            relations: d,
                            learned,
                            ..Default::default()
                        };
                        show_metrics(&label, &m);
                    }
                }
            }
        }
    }
}

/// Relation diagnostics of `relation` on `data` without training GPs
/// (they do not depend on the GP: the residuals are at observed ξ).
fn diagnostics_of(
    method: Method,
    dt: f64,
    relation: Relation,
    data: &Transitions,
) -> (
    Vec<crate::core::relations::RelationDiagnostics>,
    Vec<(usize, crate::core::relations::LearnedFit)>,
) {
    let spec = spec_with(method, dt, relation);
    let asked = spec.validate().unwrap();
    let (spec, learned) = fit_relations(&spec, data).unwrap();
    let st = spec.validate().unwrap();
    let z = gp_inputs(&st, data);
    (diagnose_relations(&asked, &st, data, &z, &[1e-4]), learned)
}

// Reference: the plants' own discretisations. The paper's pendulum is
// integrated by Dormand–Prince, where eq. 8 (trapezoid) errs only by
// (Δt³/12) θ⃛ and is the best law of its form; the semi-implicit Euler
// pendulum satisfies Δθ = Δt θ̇_{t+1} exactly. So, on data that swings
// (a random rollout and two energy-pumping ones, 300 transitions, two
// seeds) and for both reconstruction directions: trapezoid warns on the
// semi-implicit plant and not on the paper's; semi_implicit_euler warns
// on the paper's plant and not on its own; explicit Euler warns on the
// semi-implicit plant; learned never warns. On one random rollout of 40
// transitions there is too little evidence to warn about anything.
#[test]
fn relation_warnings_fire_where_the_relation_is_wrong_and_nowhere_else() {
    use crate::sim::pendulum_euler::PendulumEuler;
    let paper = Pendulum::new(PendulumParams::paper()).unwrap();
    let euler = PendulumEuler::default();
    let learned = || Relation::from_name("learned").unwrap();
    for seed in [3, 4] {
        let paper_data = swing_data(&paper, 1, 2, 100, seed);
        let euler_data = swing_data(&euler, 1, 2, 100, seed);
        for method in [Method::Integral, Method::Derivative] {
            for (plant, data, dt, relation, warns) in [
                ("paper", &paper_data, 0.1, Relation::Trapezoid, false),
                ("paper", &paper_data, 0.1, Relation::SemiImplicitEuler, true),
                ("paper", &paper_data, 0.1, learned(), false),
                ("euler", &euler_data, 0.05, Relation::Trapezoid, true),
                (
                    "euler",
                    &euler_data,
                    0.05,
                    Relation::SemiImplicitEuler,
                    false,
                ),
                ("euler", &euler_data, 0.05, learned(), false),
            ] {
                let name = relation.name();
                let (d, _) = diagnostics_of(method, dt, relation, data);
                let d = &d[0];
                assert_eq!(
                    !d.warnings.is_empty(),
                    warns,
                    "{plant} seed {seed} {method:?} {name}: q = {:?}",
                    d.learned_improvement
                );
            }
        }
        let (d, _) = diagnostics_of(Method::Integral, 0.05, Relation::Euler, &euler_data);
        assert!(
            !d[0].warnings.is_empty(),
            "explicit Euler on the semi-implicit plant"
        );
        for (sys, dt) in [(&paper as &dyn crate::sim::System, 0.1), (&euler, 0.05)] {
            let few = swing_data(sys, 1, 0, 40, seed);
            for relation in [Relation::Trapezoid, learned()] {
                let (d, _) = diagnostics_of(Method::Integral, dt, relation, &few);
                assert!(d[0].warnings.is_empty(), "{}", sys.name());
            }
        }
    }
}

// Reference: as above, end to end through training — the trained
// models' metrics carry the diagnostics: the paper's pendulum with
// trapezoid has no warning, the semi-implicit plant with trapezoid has
// one naming Δθ and advising `learned`, and with the matching relation
// none. The matching relation's learned σ_κ is also far below the
// trapezoid's there (the generalised eq. 9 sees the exact relation),
// and its held-out one-step predictions are better (NLPD).
#[test]
fn trained_models_report_relation_warnings() {
    use crate::sim::pendulum_euler::PendulumEuler;
    let opts = TrainOptions {
        budget: Budget {
            max_line_searches: 60,
            max_evaluations: 120,
            ..TrainOptions::default().budget
        },
        ..TrainOptions::default()
    };
    let paper = Pendulum::new(PendulumParams::paper()).unwrap();
    let data = swing_data(&paper, 1, 1, 100, 5);
    let m = DynamicsModel::train(spec(Method::Integral), &data, &opts).unwrap();
    let d = &m.metrics().relations[0];
    assert_eq!(
        (d.state, d.pair, d.relation.as_str()),
        (1, Some(0), "trapezoid")
    );
    assert!(
        d.warnings.is_empty(),
        "paper pendulum, trapezoid: {:?}",
        d.warnings
    );
    assert!(d.sigma_kappa_relative < 0.05, "{}", d.sigma_kappa_relative);

    let euler = PendulumEuler::default();
    let data = swing_data(&euler, 1, 2, 100, 5);
    let test = swing_data(&euler, 1, 1, 100, 6);
    let trap = DynamicsModel::train(
        spec_with(Method::Integral, 0.05, Relation::Trapezoid),
        &data,
        &opts,
    )
    .unwrap();
    let d = &trap.metrics().relations[0];
    assert_eq!(d.warnings.len(), 1);
    let msg = d.warnings[0].message(&|i| ["theta_dot", "theta"][i].to_string());
    assert!(
        msg.contains("trapezoid relation explains Δtheta worse than a learned linear one")
            && msg.contains("try relation `learned`"),
        "{msg}"
    );
    let sie = DynamicsModel::train(
        spec_with(Method::Integral, 0.05, Relation::SemiImplicitEuler),
        &data,
        &opts,
    )
    .unwrap();
    let ds = &sie.metrics().relations[0];
    assert!(ds.warnings.is_empty());
    let (kt, ks) = (d.sigma_kappa, ds.sigma_kappa);
    println!("sigma_kappa: trapezoid {kt:.3e}, semi-implicit {ks:.3e}");
    assert!(ks < 0.2 * kt, "σ_κ semi-implicit {ks} vs trapezoid {kt}");
    let (nt, _) = held_out(&trap, &test);
    let (ns, _) = held_out(&sie, &test);
    println!("held-out NLPD: trapezoid {nt:.3}, semi-implicit {ns:.3}");
    assert!(ns < nt, "{ns} vs {nt}");
}

// Reference: the plants' laws. On the paper's pendulum (swinging data,
// 300 transitions) the learned law is eq. 8 within ±0.05: a ≈ 1,
// b ≈ 0.5 (its O(Δt³) error shifts them by ~1 %); on the semi-implicit
// plant it is (1, 1), exactly its discretisation, within 4 standard
// errors. The standard errors are reported and small; derivative
// reconstruction fits the same law and uses its inverse.
#[test]
fn learned_relations_recover_the_plants_laws() {
    use crate::sim::pendulum_euler::PendulumEuler;
    let learned = || Relation::from_name("learned").unwrap();
    let paper = Pendulum::new(PendulumParams::paper()).unwrap();
    for seed in [3, 4] {
        let (_, fits) = diagnostics_of(
            Method::Integral,
            0.1,
            learned(),
            &swing_data(&paper, 1, 2, 100, seed),
        );
        let f = &fits[0].1;
        println!(
            "paper: a = {:.4} ± {:.4}, b = {:.4} ± {:.4}",
            f.law.a, f.std_errors[0], f.law.b, f.std_errors[1]
        );
        assert!(
            (f.law.a - 1.0).abs() < 0.05 && (f.law.b - 0.5).abs() < 0.05,
            "{f:?}"
        );
        assert!(f.std_errors[0] < 0.01 && f.std_errors[1] < 0.03);
    }
    let euler = PendulumEuler::default();
    let data = swing_data(&euler, 1, 2, 100, 3);
    for method in [Method::Integral, Method::Derivative] {
        let (_, fits) = diagnostics_of(method, 0.05, learned(), &data);
        let f = &fits[0].1;
        println!(
            "euler: a = {:.4} ± {:.4}, b = {:.4} ± {:.4}",
            f.law.a, f.std_errors[0], f.law.b, f.std_errors[1]
        );
        assert_eq!(fits[0].0, 0);
        for (c, se) in [(f.law.a, f.std_errors[0]), (f.law.b, f.std_errors[1])] {
            assert!((c - 1.0).abs() < 4.0 * se && se < 0.1, "{f:?}");
        }
    }
    // Trained: the model's M row is the fitted law (inverted for
    // derivative reconstruction), and the metrics carry the fit.
    let opts = TrainOptions {
        budget: Budget {
            max_line_searches: 40,
            max_evaluations: 80,
            ..TrainOptions::default().budget
        },
        ..TrainOptions::default()
    };
    for method in [Method::Integral, Method::Derivative] {
        let m = DynamicsModel::train(spec_with(method, 0.05, learned()), &data, &opts).unwrap();
        let (k, f) = &m.metrics().learned[0];
        assert_eq!(*k, 0);
        let row = m.structure().m.row(0);
        if method == Method::Integral {
            assert!((row[0] - 0.05 * f.law.a).abs() < 1e-15);
            assert!((row[3] - 0.05 * f.law.b).abs() < 1e-15);
        } else {
            assert!((row[0] + f.law.a / f.law.b).abs() < 1e-12);
            assert!((row[3] - 1.0 / (0.05 * f.law.b)).abs() < 1e-9);
        }
        assert_eq!(m.metrics().relations[0].relation, "learned");
        assert!(m.metrics().relations[0].warnings.is_empty());
    }
}

// Reference: the angle convention. The semi-implicit plant starts
// hanging at θ = π, so its θ crosses ±π all the time; the same
// transitions with every θ wrapped to (−π, π] (as a client normalising
// angles uploads them: 3.1 → −3.1 and the like) must train the same
// model — the GP sees sin θ, cos θ and the wrapped Δθ — and predict the
// same, for the standard model and with reconstruction. (Before the
// convention a 2π jump was a target of −6.2 rad.)
#[test]
fn wrapped_angles_train_the_same_model() {
    use crate::sim::pendulum_euler::PendulumEuler;
    let euler = PendulumEuler::default();
    let data = swing_data(&euler, 2, 0, 60, 9);
    let wrap = |m: &DMatrix<f64>| {
        let mut w = m.clone();
        w.column_mut(1)
            .apply(|v| *v = crate::core::data::wrap_angle(*v));
        w
    };
    let wrapped = Transitions::new(
        wrap(&data.states),
        data.actions.clone(),
        wrap(&data.next_states),
    )
    .unwrap();
    let jumps = (0..data.len())
        .filter(|&t| (wrapped.next_states[(t, 1)] - wrapped.states[(t, 1)]).abs() > 3.0)
        .count();
    assert!(jumps >= 3, "the data should cross ±π: {jumps}");
    let opts = TrainOptions {
        budget: Budget {
            max_line_searches: 30,
            max_evaluations: 60,
            ..TrainOptions::default().budget
        },
        ..TrainOptions::default()
    };
    for s in [
        spec_with(Method::Standard, 0.05, Relation::Trapezoid),
        spec_with(Method::Integral, 0.05, Relation::SemiImplicitEuler),
    ] {
        let a = DynamicsModel::train(s.clone(), &data, &opts).unwrap();
        let b = DynamicsModel::train(s, &wrapped, &opts).unwrap();
        for t in [0, 17, 55, 101] {
            let x: Vec<f64> = wrapped.states.row(t).iter().copied().collect();
            let u: Vec<f64> = wrapped.actions.row(t).iter().copied().collect();
            let (pa, pb) = (
                a.predict_point(&x, &u).unwrap(),
                b.predict_point(&x, &u).unwrap(),
            );
            // Same up to the rounding of sin(θ ± 2π) that the optimiser
            // carries along: a millionth-ish of the predictive std (a
            // 2π jump in an unwrapped target would move it by ~10³ std).
            let (dm, dc) = ((&pa.mean - &pb.mean).amax(), (&pa.cov - &pb.cov).amax());
            let (sd, cv) = (pa.cov.amax().sqrt(), pa.cov.amax());
            let m = a.spec().method;
            assert!(dm < 1e-5 * sd, "{m:?} t {t}: mean diff {dm:e} (std {sd:e})");
            assert!(dc < 1e-4 * cv, "{m:?} t {t}: cov diff {dc:e} (cov {cv:e})");
        }
    }
}

// Reference: a variance is non-negative. Sparse (FITC) models of the
// semi-implicit plant (500 swinging transitions, 250 inducing inputs,
// the experiments' sparse settings), standard and integral: the moments
// at an input covariance of 1e-10·I, and point predictions, at every
// training input and at every inducing input, have no negative
// variance (the cancellation α² − tr(K⁻¹Q) is where FITC could lose it).
#[test]
fn sparse_predictions_never_return_a_negative_variance() {
    use crate::core::moments::GaussianBlock;
    use crate::sim::pendulum_euler::PendulumEuler;
    let train = swing_data(&PendulumEuler::default(), 2, 3, 100, 3);
    let opts = TrainOptions {
        sparse: Some(SparseOptions {
            threshold: 400,
            inducing: 250,
            subset: 400,
            ..SparseOptions::default()
        }),
        budget: Budget {
            max_line_searches: 60,
            max_evaluations: 120,
            ..TrainOptions::default().budget
        },
        ..TrainOptions::default()
    };
    for method in [Method::Standard, Method::Integral] {
        let m = DynamicsModel::train(
            spec_with(method, 0.05, Relation::SemiImplicitEuler),
            &train,
            &opts,
        )
        .unwrap();
        assert!(m.metrics().sparse);
        let tiny = DMatrix::identity(3, 3) * 1e-10;
        let mut worst = f64::INFINITY;
        let mut at = |x: [f64; 3]| {
            let mo = m.moments(&DVector::from_column_slice(&x), &tiny).unwrap();
            let p = m.predict_point(&x[..2], &x[2..]).unwrap();
            for i in 0..2 {
                worst = worst.min(mo.cov[(i, i)]).min(p.cov[(i, i)]);
            }
        };
        for t in 0..train.len() {
            at([
                train.states[(t, 0)],
                train.states[(t, 1)],
                train.actions[(t, 0)],
            ]);
        }
        // Inducing inputs are over z = [θ̇, sin θ, cos θ, u].
        let u = m.gp().support.clone();
        for i in 0..u.nrows() {
            at([u[(i, 0)], u[(i, 1)].atan2(u[(i, 2)]), u[(i, 3)]]);
        }
        println!("{method:?}: smallest variance {worst:e}");
        assert!(worst >= 0.0, "{method:?}: variance {worst:e}");
    }
}
