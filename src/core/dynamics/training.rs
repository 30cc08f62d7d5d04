//! Training a [`DynamicsModel`] from transitions (MATH.md §1 and §7).
//!
//! - Standard: one GP per state change on z = [non-angle states; (sin θ,
//!   cos θ) per angle; u], targets Δx (PILCO's dynamics model).
//! - Integral / derivative: each pair has a relation
//!   ([`crate::core::relations::relation`]: eq. 8's trapezoid by default,
//!   semi-implicit or explicit Euler, a linear row, or `learned`, whose law
//!   Δp = a Δt v_t + b Δt Δv (+ terms) is first fitted by least squares on
//!   all the transitions and then used as a fixed one). The modelled
//!   member's GP (the velocity's, or the position's) is trained jointly
//!   with σ_κ and the other member's noise by the objective of
//!   [`crate::core::relations::likelihood`] (paper eq. 9, with the pair's
//!   own coupling and known part); states in no pair get ordinary GPs, and
//!   so does the partner of a linear row that involves other modelled
//!   changes (its σ_κ² is then its mean squared residual, as below). Σ_κ is
//!   the learned σ_κ², that times the inflation factor, or the user's fixed
//!   value (the joint training then holds σ_κ at it).
//! - Linear (general M): ordinary GPs for the modelled states; a learned
//!   σ_κ² is the mean squared residual of Δŝ − M ξ at the observed
//!   ξ = [x_t; u_t; Δs] (its maximum-likelihood value given ξ).
//!
//! Angle changes in every target are wrapped to (−π, π]
//! ([`Transitions::deltas_wrapped`]). The predictive GP of the modelled
//! outputs is built with the trained hyperparameters on the modelled
//! states' own data. Every reconstructed state's relation is then judged
//! on all the training data ([`crate::core::relations::diagnostics`]), and
//! the metrics carry the diagnostics, their warnings and the learned laws.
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

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use nalgebra::{DMatrix, DVector};

use super::model::{
    DynamicsModel, PairFit, TrainingMetrics, diagnose_relations, fit_relations, gp_inputs,
    modelled_targets,
};
use crate::core::CoreError;
use crate::core::data::Transitions;
use crate::core::gp::PredictiveGp;
use crate::core::gp::sparse::{self, SparseOptions};
use crate::core::gp::train::{TrainingOptions, train_gp};
use crate::core::optimize::{Budget, Options, minimize};
use crate::core::relations::likelihood::{JointHyper, JointObjective, PairData};
use crate::core::relations::{Kappa, ModelSpec, Structure};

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
    /// The most threads training may use (independent GP outputs trained
    /// at once, FITC's per-output work), and the trained model's
    /// moment-matching bound ([`DynamicsModel::set_threads`]); ≥ 1 (0 counts
    /// as 1). Results do not depend on it. Default: the machine's cores.
    pub threads: usize,
}

/// The machine's cores (1 if unknown).
pub fn available_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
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
            threads: available_cores(),
        }
    }
}

impl TrainOptions {
    /// The GP core's settings for the ordinary GPs.
    fn gp_options(&self) -> TrainingOptions {
        TrainingOptions {
            max_iterations: self.budget.max_line_searches,
            max_restarts: self.budget.max_restarts,
            threads: self.threads.max(1),
            ..TrainingOptions::default()
        }
    }
}

/// A training run as another thread sees it (the job layer's cancellation
/// flag and progress): raising `cancel` stops training at the next
/// objective evaluation of any output or pair; `done` counts optimiser
/// steps (L-BFGS iterations of the ordinary GPs, objective evaluations of
/// the joint pair objectives) against `planned`, their budgets' sum.
#[derive(Debug, Clone, Default)]
pub struct TrainWatch {
    pub cancel: Arc<AtomicBool>,
    pub done: Arc<AtomicU64>,
    pub planned: Arc<AtomicU64>,
}

impl TrainWatch {
    /// A watch whose cancellation flag is `cancel`.
    pub fn with_cancel(cancel: Arc<AtomicBool>) -> Self {
        Self {
            cancel,
            ..Self::default()
        }
    }

    /// (steps done, steps planned).
    pub fn progress(&self) -> (u64, u64) {
        (
            self.done.load(Ordering::Relaxed),
            self.planned.load(Ordering::Relaxed),
        )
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
    watch: Option<&TrainWatch>,
) -> Result<(DVector<f64>, f64), CoreError> {
    let mut obj = |th: &DVector<f64>| f(th.as_slice());
    let mut progress = |_: &crate::core::optimize::Progress| {
        if let Some(w) = watch {
            w.done.fetch_add(1, Ordering::Relaxed);
        }
    };
    let report = minimize(
        &mut obj,
        &x0,
        &Options::safe_first_step(&opts.budget),
        &mut progress,
        cancel,
    )?;
    Ok((report.params, report.value))
}

/// The joint-likelihood data of reconstructed row `row` of a pair, when
/// its relation involves no modelled change but the partner's (every law
/// does; a general linear row may not): `None` otherwise, and the row's σ_κ
/// is then learned from its residuals like a general linear relation's.
fn pair_data(
    st: &Structure,
    row: usize,
    z: &DMatrix<f64>,
    data: &Transitions,
    deltas: &DMatrix<f64>,
) -> Option<(usize, PairData)> {
    let (p, v) = st.pair_members[row]?;
    let r = st.reconstructed[row];
    let partner_state = if r == p { v } else { p };
    let partner = st.modelled_position(partner_state)?;
    let (d, u) = (st.state_dim, st.action_dim);
    let m = st.m.row(row);
    let only_partner = (0..st.n_modelled()).all(|j| j == partner || m[d + u + j] == 0.0);
    if !only_partner {
        return None;
    }
    let row_v: Vec<f64> = m.iter().copied().collect();
    Some((
        partner,
        PairData::from_row(
            z.clone(),
            &data.states,
            &data.actions,
            deltas,
            &row_v,
            r,
            partner_state,
            partner,
        ),
    ))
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
        Self::train_inner(spec, data, opts, cancel, None)
    }

    /// As [`Self::train`], watched from another thread: `watch.cancel` is
    /// checked after every objective evaluation of every output and pair
    /// (the ordinary GPs' L-BFGS included) and makes training return
    /// [`CoreError::Cancelled`]; `watch.done` / `watch.planned` tell how far
    /// it has come.
    pub fn train_watched(
        spec: ModelSpec,
        data: &Transitions,
        opts: &TrainOptions,
        watch: &TrainWatch,
    ) -> Result<Self, CoreError> {
        let cancel = || watch.cancel.load(Ordering::Relaxed);
        Self::train_inner(spec, data, opts, &cancel, Some(watch))
    }

    fn train_inner(
        spec: ModelSpec,
        data: &Transitions,
        opts: &TrainOptions,
        cancel: &dyn Fn() -> bool,
        watch: Option<&TrainWatch>,
    ) -> Result<Self, CoreError> {
        let asked: Structure = spec.validate()?;
        if data.state_dim() != asked.state_dim || data.action_dim() != asked.action_dim {
            return Err(CoreError::DimensionMismatch {
                what: "transition dimensions (states + actions)",
                expected: asked.state_dim + asked.action_dim,
                got: data.state_dim() + data.action_dim(),
            });
        }
        if data.len() < 2 {
            return Err(CoreError::NotEnoughData {
                reason: format!("training needs at least 2 transitions, got {}", data.len()),
            });
        }
        // Learned relations: fitted on all the data, then used like fixed ones.
        let (spec, learned) = fit_relations(&spec, data)?;
        let st: Structure = spec.validate()?;
        // Sparse: hyperparameters from a seeded subset (module docs).
        let sparse_opts = opts.sparse.as_ref().filter(|s| data.len() > s.threshold);
        let subset;
        let full_data = data;
        let data = match sparse_opts {
            Some(sp) => {
                sp.check()?;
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

        // Which pair (and reconstructed row) each modelled output belongs to,
        // with the pair's joint-likelihood data.
        let deltas = data.deltas_wrapped(&st.angles);
        let mut pair_of_output: Vec<Option<(usize, usize)>> = vec![None; e];
        let mut joint_data: Vec<Option<PairData>> = vec![None; f];
        for (row, pk) in st.pair_of_reconstructed.iter().enumerate() {
            if let Some(k) = *pk
                && let Some((j, pd)) = pair_data(&st, row, &z, data, &deltas)
            {
                pair_of_output[j] = Some((k, row));
                joint_data[row] = Some(pd);
            }
        }

        // Ordinary GPs, all at once (the GP core trains outputs in parallel).
        let ordinary: Vec<usize> = (0..e).filter(|&j| pair_of_output[j].is_none()).collect();
        if let Some(w) = watch {
            let joint = (e - ordinary.len()) as u64;
            w.planned.store(
                ordinary.len() as u64 * opts.budget.max_line_searches
                    + joint * opts.budget.max_evaluations,
                Ordering::Relaxed,
            );
        }
        let mut ordinary_fits = std::collections::HashMap::new();
        if !ordinary.is_empty() {
            let yo = DMatrix::from_fn(z.nrows(), ordinary.len(), |i, k| y[(i, ordinary[k])]);
            if cancel() {
                return Err(CoreError::Cancelled);
            }
            let mut gp_options = opts.gp_options();
            if let Some(w) = watch {
                gp_options.cancel = Some(w.cancel.clone());
                gp_options.iterations = Some(w.done.clone());
            }
            let trained = train_gp(&z, &yo, &gp_options, None)?;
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
                    let pd = joint_data[row].take().ok_or_else(|| {
                        CoreError::Optimisation(format!("pair {k} has no joint data"))
                    })?;
                    let mut obj = JointObjective::new(pd)?;
                    let choice = st.kappa[row];
                    if let Kappa::Variance(variance) = choice {
                        obj = obj.with_fixed_kappa(variance)?;
                    }
                    let fobj = |th: &[f64]| obj.objective(th);
                    let (th, v) = minimise(&fobj, obj.initial(), opts, cancel, watch)?;
                    let jh = JointHyper::from_slice(th.as_slice())?;
                    let (parts, _) = obj.nlml_with_gradient(th.as_slice())?;
                    let learned = jh.kappa_std();
                    let used = match choice {
                        Kappa::Learned => learned * learned,
                        Kappa::Factor(factor) => factor * learned * learned,
                        Kappa::Variance(variance) => variance,
                    };
                    let (sigma_p, sigma_v) = if st.reconstructed[row] == spec.pairs[k].position {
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

        // Back to all the transitions.
        let data = full_data;
        let (z, y) = if sparse_opts.is_some() {
            (gp_inputs(&st, data), modelled_targets(&st, data))
        } else {
            (z, y)
        };
        // Rows without joint training (a general linear relation, or a
        // pair's linear row that involves other modelled changes): σ_κ² is
        // the mean squared residual at the observed ξ.
        let residual_rows: Vec<usize> = (0..f)
            .filter(|&row| {
                !pairs
                    .iter()
                    .any(|p: &PairFit| Some(p.pair) == st.pair_of_reconstructed[row])
            })
            .collect();
        if !residual_rows.is_empty() {
            let dx = data.deltas_wrapped(&st.angles);
            let (d, u) = (st.state_dim, st.action_dim);
            for &row in &residual_rows {
                let i = st.reconstructed[row];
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
                    Kappa::Factor(factor) => factor * learned,
                    Kappa::Variance(variance) => variance,
                };
            }
        }

        let (gp, max_jitter) = match sparse_opts {
            None => {
                let (gp, diag) = PredictiveGp::from_hyperparameters(&z, &y, &hypers)?;
                (gp, diag.max_jitter())
            }
            Some(sp) => {
                let threads = opts.threads.max(1);
                if cancel() {
                    return Err(CoreError::Cancelled);
                }
                let (inducing, _) = sparse::choose_inducing(&z, &y, &hypers, sp, threads, None)?;
                let (gp, diag) =
                    sparse::fitc_from_hyperparameters(&z, &y, &inducing, &hypers, threads)?;
                (gp, diag.iter().map(|d| d.1).fold(0.0, f64::max))
            }
        };
        let relations = diagnose_relations(&asked, &st, data, &z, kappa_var.as_slice());
        let metrics = TrainingMetrics {
            n: data.len(),
            output_nlml,
            pairs,
            max_jitter,
            sparse: sparse_opts.is_some(),
            imported: false,
            relations,
            learned,
        };
        let mut model = DynamicsModel::from_parts(spec, gp, kappa_var, rec_noise, metrics)?;
        model.set_threads(opts.threads);
        Ok(model)
    }
}
