//! Training a [`DynamicsModel`] from transitions (MATH.md §1 and §7).
//!
//! - Standard: one GP per state change on z = [non-angle states; (sin θ,
//!   cos θ) per angle; u], targets Δx (PILCO's dynamics model).
//! - Integral / derivative: for each pair the modelled member's GP (the
//!   velocity's, or the position's) is trained jointly with σ_κ and the
//!   other member's noise by the objective of
//!   [`crate::core::relations::likelihood`] (paper eq. 9); states in no pair
//!   get ordinary GPs. Σ_κ is then the learned σ_κ², that times the
//!   inflation factor, or the user's fixed value (the joint training then
//!   holds σ_κ at it).
//! - Linear (general M): ordinary GPs for the modelled states; a learned
//!   σ_κ² is the mean squared residual of Δŝ − M ξ at the observed
//!   ξ = [x_t; u_t; Δs] (its maximum-likelihood value given ξ).
//!
//! The predictive GP of the modelled outputs is built with the trained
//! hyperparameters on the modelled states' own data.
//!
//! Sparse (with [`TrainOptions::sparse`] and n above its threshold; PILCO
//! `gp/train.m` with `dynmodel.induce`): every hyperparameter (and σ_κ) is
//! trained as above on a seeded random subset of the transitions, then the
//! predictive GP is FITC on all n transitions with M inducing inputs chosen
//! among all GP inputs by k-means++ seeding in length-scale-scaled space and,
//! with [`SparseOptions::optimise_inducing`], optimised on the FITC
//! likelihood of all n ([`sparse::choose_inducing`],
//! [`sparse::fitc_from_hyperparameters`]).
//! Moment matching and every Jacobian then cost what a full GP on M points
//! costs. σ_κ of the general linear relation uses all n residuals.

use nalgebra::{DMatrix, DVector};

use super::model::{DynamicsModel, PairFit, TrainingMetrics, gp_inputs, modelled_targets};
use crate::core::CoreError;
use crate::core::data::Transitions;
use crate::core::gp::PredictiveGp;
use crate::core::gp::sparse::{self, SparseOptions};
use crate::core::gp::train::{TrainingOptions, train_gp};
use crate::core::optimize::{Budget, minimize};
use crate::core::relations::likelihood::{JointHyper, JointObjective, PairData};
use crate::core::relations::{Kappa, Method, ModelSpec, Structure};

/// Optimiser budget for each GP (or pair) trained, and when to go sparse.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainOptions {
    /// Line searches, evaluations and restarts per optimisation: used as is
    /// for each pair's joint objective; the ordinary GPs (trained by the GP
    /// core, [`train_gp`]) get its line searches as their iteration budget
    /// and its restarts.
    pub budget: Budget,
    /// FITC (module docs of [`crate::core::gp::sparse`]) when the data has
    /// more than `threshold` transitions; `None`: always the full GP.
    pub sparse: Option<SparseOptions>,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            budget: Budget {
                max_line_searches: 150,
                max_evaluations: 300,
                max_restarts: 3,
                memory: 10,
            },
            sparse: None,
        }
    }
}

impl TrainOptions {
    /// The GP core's settings for the ordinary GPs.
    fn gp_options(&self) -> TrainingOptions {
        TrainingOptions {
            max_iterations: self.budget.max_line_searches,
            max_restarts: self.budget.max_restarts,
            ..TrainingOptions::default()
        }
    }
}

/// A training objective: value and gradient at θ.
type TrainObjective<'a> = dyn Fn(&[f64]) -> Result<(f64, DVector<f64>), CoreError> + 'a;

/// Minimises a training objective with the shared optimiser
/// ([`crate::core::optimize::minimize`]: L-BFGS, More–Thuente, safe first
/// step, restarts from the best point after a failed line search,
/// cancellation). Returns (θ*, f(θ*)).
fn minimise(
    f: &TrainObjective<'_>,
    x0: DVector<f64>,
    opts: &TrainOptions,
    cancel: &dyn Fn() -> bool,
) -> Result<(DVector<f64>, f64), CoreError> {
    let mut obj = |th: &DVector<f64>| f(th.as_slice());
    let report = minimize(&mut obj, &x0, &opts.budget, &mut |_, _| {}, cancel)?;
    Ok((report.params, report.value))
}

/// The pair data of the pair `k` of a spec, for its method.
fn pair_data(spec: &ModelSpec, k: usize, z: &DMatrix<f64>, data: &Transitions) -> PairData {
    let p = spec.pairs[k];
    let dx = data.deltas();
    let v_t = data.states.column(p.velocity).into_owned();
    let dp = dx.column(p.position).into_owned();
    let dv = dx.column(p.velocity).into_owned();
    if spec.method == Method::Integral {
        PairData::integral(z.clone(), &v_t, &dp, &dv, spec.dt)
    } else {
        PairData::derivative(z.clone(), &v_t, &dp, &dv, spec.dt)
    }
}

impl DynamicsModel {
    /// Trains a model of `spec` on `data` (n ≥ 2 transitions).
    pub fn train(
        spec: ModelSpec,
        data: &Transitions,
        opts: &TrainOptions,
    ) -> Result<Self, CoreError> {
        Self::train_with_cancel(spec, data, opts, &|| false)
    }

    /// As [`Self::train`]; `cancel()` is checked before every evaluation of
    /// a joint objective and before and after the ordinary GPs' training
    /// (which runs to completion once started), and makes training return
    /// [`CoreError::Cancelled`].
    pub fn train_with_cancel(
        spec: ModelSpec,
        data: &Transitions,
        opts: &TrainOptions,
        cancel: &dyn Fn() -> bool,
    ) -> Result<Self, CoreError> {
        let st: Structure = spec.validate()?;
        if data.state_dim() != st.state_dim || data.action_dim() != st.action_dim {
            return Err(CoreError::DimensionMismatch {
                what: "transition dimensions (states + actions)",
                expected: st.state_dim + st.action_dim,
                got: data.state_dim() + data.action_dim(),
            });
        }
        if data.len() < 2 {
            return Err(CoreError::NotEnoughData {
                reason: format!("training needs at least 2 transitions, got {}", data.len()),
            });
        }
        // Sparse: hyperparameters from a seeded subset (module docs).
        let sparse_opts = opts.sparse.as_ref().filter(|s| data.len() > s.threshold);
        let subset;
        let full_data = data;
        let data = match sparse_opts {
            Some(sp) => {
                sp.validate()?;
                subset =
                    full_data.select(&sparse::random_subset(full_data.len(), sp.subset, sp.seed));
                &subset
            }
            None => full_data,
        };
        let z = gp_inputs(&st, data);
        let y = modelled_targets(&st, data);
        let e = st.n_modelled();
        let f = st.n_reconstructed();

        // Which pair (and reconstructed row) each modelled output belongs to.
        let mut pair_of_output: Vec<Option<(usize, usize)>> = vec![None; e];
        for (row, pk) in st.pair_of_reconstructed.iter().enumerate() {
            if let Some(k) = *pk {
                let p = spec.pairs[k];
                let other = if spec.method == Method::Integral {
                    p.velocity
                } else {
                    p.position
                };
                let j = st.modelled_position(other).ok_or_else(|| {
                    CoreError::InvalidSpec(format!("pair {k}: its modelled member is not modelled"))
                })?;
                pair_of_output[j] = Some((k, row));
            }
        }

        // Ordinary GPs, all at once (the GP core trains outputs in parallel).
        let ordinary: Vec<usize> = (0..e).filter(|&j| pair_of_output[j].is_none()).collect();
        let mut ordinary_fits = std::collections::HashMap::new();
        if !ordinary.is_empty() {
            let yo = DMatrix::from_fn(z.nrows(), ordinary.len(), |i, k| y[(i, ordinary[k])]);
            if cancel() {
                return Err(CoreError::Cancelled);
            }
            let trained = train_gp(&z, &yo, &opts.gp_options(), None)?;
            if cancel() {
                return Err(CoreError::Cancelled);
            }
            for (k, &j) in ordinary.iter().enumerate() {
                ordinary_fits.insert(
                    j,
                    (
                        trained.gp.outputs[k].hyper.clone(),
                        trained.reports[k].final_nlml,
                    ),
                );
            }
        }

        let mut hypers = Vec::with_capacity(e);
        let mut output_nlml = Vec::with_capacity(e);
        let mut pairs = Vec::new();
        let mut kappa_var = DVector::zeros(f);
        let mut rec_noise = DVector::zeros(f);
        for (j, owner) in pair_of_output.iter().enumerate() {
            match *owner {
                None => {
                    let (h, v) = ordinary_fits.remove(&j).ok_or_else(|| {
                        CoreError::Optimisation(format!("output {j} was not trained"))
                    })?;
                    hypers.push(h);
                    output_nlml.push(v);
                }
                Some((k, row)) => {
                    let mut obj = JointObjective::new(pair_data(&spec, k, &z, data))?;
                    let choice = st.kappa[row];
                    if let Kappa::Fixed { variance } = choice {
                        obj = obj.with_fixed_kappa(variance)?;
                    }
                    let fobj = |th: &[f64]| obj.objective(th);
                    let (th, v) = minimise(&fobj, obj.initial(), opts, cancel)?;
                    let jh = JointHyper::from_slice(th.as_slice())?;
                    let (parts, _) = obj.nlml_with_gradient(th.as_slice())?;
                    let learned = jh.kappa_std();
                    let used = match choice {
                        Kappa::Learned => learned * learned,
                        Kappa::Inflated { factor } => factor * learned * learned,
                        Kappa::Fixed { variance } => variance,
                    };
                    let (sigma_p, sigma_v) = if spec.method == Method::Integral {
                        (jh.reconstructed_noise_std(), jh.modelled_noise_std())
                    } else {
                        (jh.modelled_noise_std(), jh.reconstructed_noise_std())
                    };
                    kappa_var[row] = used;
                    rec_noise[row] = jh.reconstructed_noise_std().powi(2);
                    pairs.push(PairFit {
                        pair: k,
                        sigma_kappa: if obj.fixed_kappa_var().is_some() {
                            used.sqrt()
                        } else {
                            learned
                        },
                        sigma_p,
                        sigma_v,
                        nlml_joint: parts.joint,
                        nlml_aux: parts.aux,
                        kappa_var: used,
                    });
                    hypers.push(jh.modelled);
                    output_nlml.push(v);
                }
            }
        }

        // General linear relation: σ_κ² from the residuals at observed ξ.
        let data = full_data;
        let (z, y) = if sparse_opts.is_some() {
            (gp_inputs(&st, data), modelled_targets(&st, data))
        } else {
            (z, y)
        };
        if spec.method == Method::Linear {
            let dx = data.deltas();
            let (d, u) = (st.state_dim, st.action_dim);
            for (row, &i) in st.reconstructed.iter().enumerate() {
                let mut ss = 0.0;
                for t in 0..data.len() {
                    let mut pred = 0.0;
                    for c in 0..d {
                        pred += st.m[(row, c)] * data.states[(t, c)];
                    }
                    for c in 0..u {
                        pred += st.m[(row, d + c)] * data.actions[(t, c)];
                    }
                    for c in 0..e {
                        pred += st.m[(row, d + u + c)] * y[(t, c)];
                    }
                    let r = dx[(t, i)] - pred;
                    ss += r * r;
                }
                let learned = ss / data.len() as f64;
                kappa_var[row] = match st.kappa[row] {
                    Kappa::Learned => learned,
                    Kappa::Inflated { factor } => factor * learned,
                    Kappa::Fixed { variance } => variance,
                };
            }
        }

        let (gp, max_jitter) = match sparse_opts {
            None => {
                let (gp, diag) = PredictiveGp::from_hyperparameters(&z, &y, &hypers)?;
                (gp, diag.max_jitter())
            }
            Some(sp) => {
                let threads = TrainingOptions::default().threads;
                if cancel() {
                    return Err(CoreError::Cancelled);
                }
                let (inducing, _) = sparse::choose_inducing(&z, &y, &hypers, sp, threads, None)?;
                let (gp, diag) =
                    sparse::fitc_from_hyperparameters(&z, &y, &inducing, &hypers, threads)?;
                (gp, diag.iter().map(|d| d.1).fold(0.0, f64::max))
            }
        };
        let metrics = TrainingMetrics {
            n: data.len(),
            output_nlml,
            pairs,
            max_jitter,
            sparse: sparse_opts.is_some(),
            imported: false,
        };
        DynamicsModel::from_parts(spec, gp, kappa_var, rec_noise, metrics)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::core::moments::testing::rng;
    use crate::core::relations::PositionVelocityPair;
    use crate::sim::pendulum::{Pendulum, PendulumParams};
    use crate::sim::random_rollout;

    /// `rollouts` random-torque rollouts of `steps` transitions each from the
    /// paper's pendulum (Dormand–Prince, Δt = 0.1 s, measurement noise std
    /// 0.01); shared with `core::propagate`'s model tests.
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
            let full =
                DynamicsModel::train(spec(method), &train, &TrainOptions::default()).unwrap();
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
        s.kappa = vec![Kappa::Inflated { factor: 10.0 }];
        let inflated = DynamicsModel::train(s, &train, &opts).unwrap();
        let p = &inflated.metrics().pairs[0];
        assert!((inflated.kappa_var()[0] - 10.0 * p.sigma_kappa.powi(2)).abs() < 1e-15);
        let mut s = spec(Method::Integral);
        s.kappa = vec![Kappa::Fixed { variance: 1e-8 }];
        let fixed = DynamicsModel::train(s, &train, &opts).unwrap();
        assert_eq!(fixed.kappa_var()[0], 1e-8);
    }
}
