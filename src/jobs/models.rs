//! Dynamics models between the store and the core: the stored form of a
//! model request ([`ModelRequest`], the `models.spec` column) and of a fitted
//! model ([`FittedParams`], `models.params`; [`MetricsDoc`], `models.metrics`),
//! and the conversions to and from [`DynamicsModel`].
//!
//! A fitted model is stored as its hyperparameters (log space, PILCO's
//! `hyp` layout, so nothing is lost in a round trip), its Σ_κ and the ids of
//! the rollouts it was conditioned on. Rebuilding it
//! ([`rebuild`]) conditions the GP on exactly those rollouts again, which
//! is the same computation training ends with, so a rebuilt model predicts
//! bit for bit what the trained one did.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use nalgebra::DVector;
use serde::{Deserialize, Serialize};
use uuid::Uuid;

use crate::core::CoreError;
use crate::core::data::Transitions;
use crate::core::dynamics::training::TrainWatch;
use crate::core::dynamics::{DynamicsModel, FittedSupport, TrainOptions, TrainingMetrics};
use crate::core::gp::SeArdHyper;
use crate::core::gp::sparse::SparseOptions;
use crate::core::optimize::Budget;
use crate::core::relations::{Kappa, Method, ModelSpec, PairLaw, PositionVelocityPair, Relation};
use crate::store::datasets::Dataset;

/// A validated model request, as stored in `models.spec`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelRequest {
    /// `standard`, `integral` or `derivative`.
    pub method: String,
    pub state_dim: usize,
    pub action_dim: usize,
    pub dt: f64,
    pub angles: Vec<usize>,
    /// (position, velocity) state indices.
    pub pairs: Vec<(usize, usize)>,
    /// Σ_κ per reconstructed state, one for all, or none for learned
    /// everywhere ([`ModelSpec::kappa`]). Rows from before the one Σ_κ
    /// shape hold `"learned"`, `{"fixed_std": [σ…]}` or `{"inflate": f}`
    /// ([`crate::stored::model_kappa`]).
    #[serde(deserialize_with = "crate::stored::model_kappa")]
    pub kappa: Vec<Kappa>,
    /// Training budget: L-BFGS line searches, objective evaluations and
    /// restarts per optimisation.
    pub max_iters: u64,
    pub max_evaluations: u64,
    pub restarts: usize,
    /// The rollouts the model is trained on (resolved when it was created).
    pub rollout_ids: Vec<Uuid>,
    /// Sparse (FITC) training; `None` (and rows stored before sparse
    /// models existed): always the full GP.
    #[serde(default)]
    pub sparse: Option<SparseOptions>,
    /// The relation of each pair as asked (one per pair, or one for all;
    /// empty, and rows stored before relations existed: eq. 8's trapezoid).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub relations: Vec<Relation>,
}

impl ModelRequest {
    /// A `method` model of dataset `ds` (its dimensions, Δt, angles and
    /// position–velocity pairs) trained on `rollout_ids` within `budget`'s
    /// line searches, evaluations and restarts: learned Σ_κ, the default
    /// relations, full GPs, until the caller sets them. The one way the API
    /// and an experiment's stored models make a request.
    pub fn new(method: Method, ds: &Dataset, rollout_ids: Vec<Uuid>, budget: &Budget) -> Self {
        Self {
            method: method.name().to_string(),
            state_dim: ds.state_dim,
            action_dim: ds.action_dim,
            dt: ds.dt,
            angles: ds.spec.angle_states.clone(),
            pairs: ds.spec.position_velocity_pairs.clone(),
            kappa: Vec::new(),
            max_iters: budget.max_line_searches,
            max_evaluations: budget.max_evaluations,
            restarts: budget.max_restarts,
            rollout_ids,
            sparse: None,
            relations: Vec::new(),
        }
    }

    /// The core's model specification.
    pub fn to_spec(&self) -> Result<ModelSpec, CoreError> {
        let method = Method::from_name(&self.method)
            .ok_or_else(|| CoreError::InvalidSpec(format!("unknown method {:?}", self.method)))?;
        let pairs = self
            .pairs
            .iter()
            .map(|&(position, velocity)| PositionVelocityPair { position, velocity })
            .collect();
        let mut spec = ModelSpec::with_pairs(
            method,
            self.state_dim,
            self.action_dim,
            self.dt,
            self.angles.clone(),
            pairs,
        );
        if method == Method::Standard {
            spec.pairs.clear();
        } else {
            spec.relations = self.relations.clone();
            spec.kappa = self.kappa.clone();
        }
        Ok(spec)
    }

    pub fn train_options(&self) -> TrainOptions {
        TrainOptions {
            budget: Budget {
                max_line_searches: self.max_iters,
                max_evaluations: self.max_evaluations,
                max_restarts: self.restarts,
                ..TrainOptions::default().budget
            },
            sparse: self.sparse,
            ..TrainOptions::default()
        }
    }
}

/// A fitted model's parameters, as stored in `models.params`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FittedParams {
    /// States with a GP, increasing index (the order of `hyper_log`).
    pub modelled: Vec<usize>,
    /// Reconstructed states (the order of `kappa_var`).
    pub reconstructed: Vec<usize>,
    /// Per modelled state, PILCO's `hyp` column `[log ℓ_1 … log ℓ_A, log α, log σ_ε]`.
    pub hyper_log: Vec<Vec<f64>>,
    /// σ_κ² per reconstructed state.
    pub kappa_var: Vec<f64>,
    /// Observation-noise variance per reconstructed state (0 if unknown).
    pub reconstructed_noise_var: Vec<f64>,
    /// A sparse (FITC) model's inducing inputs (M rows over the GP input z),
    /// so a rebuilt model predicts with exactly the trained one's; `None`
    /// for a full GP (and for rows written before sparse models existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inducing: Option<Vec<Vec<f64>>>,
    /// Per pair, the law a `learned` relation was fitted to (`None` for the
    /// other pairs), so a rebuilt model predicts with exactly the trained
    /// one's relation; empty without learned relations.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub fitted_laws: Vec<Option<PairLaw>>,
}

/// What a model is stored with for the client to see, `models.metrics`:
/// the core's [`TrainingMetrics`] as they are (its fields at the top level
/// of the row, as rows have always held them) with what only the job knows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct MetricsDoc {
    #[serde(flatten)]
    pub training: TrainingMetrics,
    /// Wall-clock seconds the training took.
    pub seconds: f64,
    /// Inducing inputs a sparse model predicts with (M); `None` for a full GP.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inducing: Option<usize>,
}

impl MetricsDoc {
    /// A model's metrics, with the inducing-input count of a sparse one.
    pub fn from_model(model: &DynamicsModel, seconds: f64) -> Self {
        let training = model.metrics().clone();
        let inducing = training.sparse.then(|| model.gp().support.nrows());
        Self {
            training,
            seconds,
            inducing,
        }
    }
}

impl FittedParams {
    pub fn from_model(model: &DynamicsModel) -> Self {
        let st = model.structure();
        Self {
            modelled: st.modelled.clone(),
            reconstructed: st.reconstructed.clone(),
            hyper_log: model
                .gp()
                .outputs
                .iter()
                .map(|o| o.hyper.to_vec().iter().copied().collect())
                .collect(),
            kappa_var: model.kappa_var().iter().copied().collect(),
            reconstructed_noise_var: model.reconstructed_noise_var().iter().copied().collect(),
            inducing: model.metrics().sparse.then(|| {
                let u = &model.gp().support;
                (0..u.nrows())
                    .map(|i| u.row(i).iter().copied().collect())
                    .collect()
            }),
            fitted_laws: fitted_laws(model.spec()),
        }
    }

    pub fn hypers(&self) -> Vec<SeArdHyper> {
        self.hyper_log
            .iter()
            .map(|h| SeArdHyper::from_slice(h))
            .collect()
    }
}

/// Per pair of a trained model's specification, the law its `learned`
/// relation was fitted to ([`ModelSpec::with_fitted_laws`] puts a
/// [`Relation::Law`] in its place); empty when no pair has one.
pub fn fitted_laws(spec: &ModelSpec) -> Vec<Option<PairLaw>> {
    if !spec.relations.iter().any(|r| matches!(r, Relation::Law(_))) {
        return Vec::new();
    }
    spec.pair_relations()
        .map(|rs| {
            rs.into_iter()
                .map(|r| match r {
                    Relation::Law(l) => Some(l),
                    _ => None,
                })
                .collect()
        })
        .unwrap_or_default()
}

/// Trains a model of `req` on `data` on up to `threads` threads
/// (CPU-heavy: run it on a job thread; the model keeps the bound for its
/// predictions); `watch.cancel` is checked after every objective
/// evaluation, and `watch` counts the optimiser's steps.
pub fn train(
    req: &ModelRequest,
    data: &Transitions,
    threads: usize,
    watch: &TrainWatch,
) -> Result<(DynamicsModel, FittedParams), CoreError> {
    let spec = req.to_spec()?;
    let opts = TrainOptions {
        threads,
        ..req.train_options()
    };
    let model = DynamicsModel::train_watched(spec, data, &opts, watch)?;
    let params = FittedParams::from_model(&model);
    Ok((model, params))
}

/// Builds a model from given hyperparameters (PILCO `hyp` columns, log
/// space) and Σ_κ, conditioned on `data`, without training (the import path).
pub fn import(
    req: &ModelRequest,
    data: &Transitions,
    hyper_log: Vec<Vec<f64>>,
    kappa_var: Vec<f64>,
) -> Result<(DynamicsModel, FittedParams), CoreError> {
    let spec = req.to_spec()?;
    let hypers: Vec<SeArdHyper> = hyper_log
        .iter()
        .map(|h| SeArdHyper::from_slice(h))
        .collect();
    let model = DynamicsModel::from_hyperparameters(spec, data, &hypers, &kappa_var)?;
    let params = FittedParams::from_model(&model);
    Ok((model, params))
}

/// Rebuilds a stored model on the data it was fitted to
/// ([`DynamicsModel::from_fitted`]). A sparse model (`metrics.sparse`) is
/// rebuilt as FITC on its stored inducing inputs or, for rows without them
/// (models stored by experiments), on the inducing inputs training chose
/// ([`FittedSupport::Seeded`]: the same seeded selection, deterministic).
pub fn rebuild(
    req: &ModelRequest,
    params: &FittedParams,
    metrics: &MetricsDoc,
    data: &Transitions,
) -> Result<DynamicsModel, CoreError> {
    let mut spec = req.to_spec()?;
    if !params.fitted_laws.is_empty() {
        spec = spec.with_fitted_laws(&params.fitted_laws)?;
    }
    let support = match (&params.inducing, req.sparse) {
        _ if !metrics.training.sparse => FittedSupport::Full,
        (Some(rows), _) => {
            let a = spec.validate()?.gp_input_dim();
            if rows.is_empty() || rows.iter().any(|r| r.len() != a) {
                return Err(CoreError::InvalidSpec(format!(
                    "stored inducing inputs: need rows of {a} values"
                )));
            }
            FittedSupport::Inducing(nalgebra::DMatrix::from_fn(rows.len(), a, |i, j| rows[i][j]))
        }
        (None, Some(sp)) => FittedSupport::Seeded(sp),
        (None, None) => {
            return Err(CoreError::InvalidSpec(
                "a sparse model without inducing inputs or sparse settings".into(),
            ));
        }
    };
    DynamicsModel::from_fitted(
        spec,
        data,
        &params.hypers(),
        support,
        DVector::from_column_slice(&params.kappa_var),
        DVector::from_column_slice(&params.reconstructed_noise_var),
        metrics.training.clone(),
    )
}

/// Names of the GP input dimensions z (the layout of length-scales):
/// non-angle states, then sin and cos of each angle state, then actions.
pub fn gp_input_names(req: &ModelRequest, state_names: &[String]) -> Vec<String> {
    let name = |i: usize| {
        state_names
            .get(i)
            .cloned()
            .unwrap_or_else(|| format!("x{i}"))
    };
    let mut angles = req.angles.clone();
    angles.sort_unstable();
    let mut out: Vec<String> = (0..req.state_dim)
        .filter(|i| !angles.contains(i))
        .map(name)
        .collect();
    for &a in &angles {
        out.push(format!("sin({})", name(a)));
        out.push(format!("cos({})", name(a)));
    }
    out.extend((0..req.action_dim).map(|j| format!("u{j}")));
    out
}

/// Rebuilt models kept in memory, so predictions do not refactor K_y.
#[derive(Debug, Clone, Default)]
pub struct ModelCache {
    inner: Arc<Mutex<HashMap<Uuid, Arc<DynamicsModel>>>>,
}

/// Models kept at most; beyond that an arbitrary one is dropped.
const CACHE_CAPACITY: usize = 32;

impl ModelCache {
    pub fn get(&self, id: Uuid) -> Option<Arc<DynamicsModel>> {
        self.inner.lock().ok()?.get(&id).cloned()
    }

    /// Forgets a model (it was deleted).
    pub fn remove(&self, id: Uuid) {
        if let Ok(mut m) = self.inner.lock() {
            m.remove(&id);
        }
    }

    pub fn put(&self, id: Uuid, model: Arc<DynamicsModel>) {
        if let Ok(mut m) = self.inner.lock() {
            if m.len() >= CACHE_CAPACITY
                && let Some(k) = m.keys().next().copied()
            {
                m.remove(&k);
            }
            m.insert(id, model);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::dynamics::PairFit;
    use crate::core::moments::GaussianBlock;
    use crate::core::moments::testing::rng;
    use crate::sim::pendulum::{Pendulum, PendulumParams};
    use crate::sim::random_rollout;

    fn request(method: &str, sparse: Option<SparseOptions>) -> ModelRequest {
        ModelRequest {
            method: method.into(),
            state_dim: 2,
            action_dim: 1,
            dt: 0.1,
            angles: vec![1],
            pairs: vec![(1, 0)],
            kappa: Vec::new(),
            max_iters: 40,
            max_evaluations: 80,
            restarts: 1,
            rollout_ids: Vec::new(),
            sparse,
            relations: Vec::new(),
        }
    }

    /// Reference: the trained model's own moments. A sparse model rebuilt
    /// from its stored parameters (inducing inputs stored, the API's path)
    /// or without them (experiments' rows: the seeded selection repeated)
    /// predicts exactly what the trained one does; a stored row of a full
    /// model stays a full GP.
    #[test]
    fn rebuilt_sparse_model_predicts_like_the_trained_one() {
        let sys = Pendulum::new(PendulumParams::paper()).unwrap();
        let mut r = rng(5);
        let mut data = Transitions::empty(2, 1);
        for _ in 0..3 {
            let ro = random_rollout(&sys, 30, &mut r).unwrap();
            data.extend(&ro.transitions().unwrap()).unwrap();
        }
        let m = DVector::from_vec(vec![0.1, 0.2, 0.5]);
        let s = nalgebra::DMatrix::identity(3, 3) * 1e-3;
        let sp = SparseOptions {
            threshold: 50,
            inducing: 20,
            subset: 60,
            seed: 3,
            ..SparseOptions::default()
        };
        for method in ["standard", "integral"] {
            let req = request(method, Some(sp));
            let (model, params) = train(&req, &data, 1, &TrainWatch::default()).unwrap();
            assert!(model.metrics().sparse);
            assert_eq!(model.gp().support.nrows(), 20);
            let metrics = MetricsDoc::from_model(&model, 0.0);
            assert_eq!(metrics.inducing, Some(20));
            let want = model.moments(&m, &s).unwrap();
            let mut without = params.clone();
            without.inducing = None;
            for p in [&params, &without] {
                let back: FittedParams =
                    serde_json::from_value(serde_json::to_value(p).unwrap()).unwrap();
                let rebuilt = rebuild(&req, &back, &metrics, &data).unwrap();
                let got = rebuilt.moments(&m, &s).unwrap();
                assert_eq!(rebuilt.gp().support.nrows(), 20);
                assert!((&got.mean - &want.mean).amax() < 1e-12, "{method}");
                assert!((&got.cov - &want.cov).amax() < 1e-12, "{method}");
            }
        }
        // Below the threshold the same request trains (and rebuilds) a full GP.
        let req = request(
            "standard",
            Some(SparseOptions {
                threshold: 1000,
                ..sp
            }),
        );
        let (model, params) = train(&req, &data, 1, &TrainWatch::default()).unwrap();
        assert!(!model.metrics().sparse && params.inducing.is_none());
        let metrics = MetricsDoc::from_model(&model, 0.0);
        let rebuilt = rebuild(&req, &params, &metrics, &data).unwrap();
        assert_eq!(rebuilt.gp().support.nrows(), data.len());
    }

    /// Reference: the trained model's own moments. A model with a learned
    /// relation stores the fitted law (`fitted_laws`), its metrics the
    /// diagnostics and the fit; rebuilt from the stored rows it predicts
    /// exactly what the trained one does, with the same law. Without the
    /// stored law the request alone cannot predict (it has no fit).
    #[test]
    fn a_learned_relation_is_stored_and_rebuilt_exactly() {
        let sys = Pendulum::new(PendulumParams::paper()).unwrap();
        let mut r = rng(8);
        let mut data = Transitions::empty(2, 1);
        for _ in 0..2 {
            let ro = random_rollout(&sys, 30, &mut r).unwrap();
            data.extend(&ro.transitions().unwrap()).unwrap();
        }
        let mut req = request("integral", None);
        req.relations = vec![Relation::from_name("learned").unwrap()];
        let back: ModelRequest =
            serde_json::from_value(serde_json::to_value(&req).unwrap()).unwrap();
        assert_eq!(back, req);
        let (model, params) = train(&req, &data, 1, &TrainWatch::default()).unwrap();
        assert_eq!(params.fitted_laws.len(), 1);
        let law = params.fitted_laws[0].clone().unwrap();
        assert_eq!(
            (law.a, law.b),
            (
                model.metrics().learned[0].1.law.a,
                model.metrics().learned[0].1.law.b
            )
        );
        let metrics = MetricsDoc::from_model(&model, 0.0);
        assert_eq!(metrics.training.relations.len(), 1);
        assert_eq!(metrics.training.relations[0].relation, "learned");
        assert_eq!(metrics.training.learned.len(), 1);
        let params: FittedParams =
            serde_json::from_value(serde_json::to_value(&params).unwrap()).unwrap();
        let metrics: MetricsDoc =
            serde_json::from_value(serde_json::to_value(&metrics).unwrap()).unwrap();
        let rebuilt = rebuild(&req, &params, &metrics, &data).unwrap();
        assert_eq!(rebuilt.metrics().relations, model.metrics().relations);
        let m = DVector::from_vec(vec![0.3, 2.9, -1.0]);
        let s = nalgebra::DMatrix::identity(3, 3) * 1e-3;
        let (want, got) = (
            model.moments(&m, &s).unwrap(),
            rebuilt.moments(&m, &s).unwrap(),
        );
        assert!((&got.mean - &want.mean).amax() < 1e-12);
        assert!((&got.cov - &want.cov).amax() < 1e-12);
        let mut without = params.clone();
        without.fitted_laws.clear();
        assert!(rebuild(&req, &without, &metrics, &data).is_err());
        // Rows stored before relations existed read as trapezoid.
        let mut old = serde_json::to_value(request("integral", None)).unwrap();
        old.as_object_mut().unwrap().remove("relations");
        let old: ModelRequest = serde_json::from_value(old).unwrap();
        assert!(old.relations.is_empty());
        assert_eq!(
            old.to_spec().unwrap().pair_relations().unwrap(),
            vec![Relation::Trapezoid]
        );
    }

    /// Reference: a `models.metrics` row as the field-by-field document
    /// of earlier versions wrote it (its fields at the top level; before
    /// relation diagnostics existed, without `relations` and `learned`)
    /// decodes into the core's metrics with the job's two fields beside
    /// them, and is written back as the same document.
    #[test]
    fn metrics_of_stored_rows_keep_decoding() {
        let row = serde_json::json!({
            "n": 60,
            "output_nlml": [1.5, -2.25],
            "pairs": [{
                "pair": 0,
                "sigma_kappa": 0.01,
                "sigma_p": 0.002,
                "sigma_v": 0.03,
                "nlml_joint": -40.5,
                "nlml_aux": 3.0,
                "kappa_var": 0.0001
            }],
            "max_jitter": 0.0,
            "sparse": true,
            "imported": false,
            "seconds": 1.25,
            "inducing": 20
        });
        let doc: MetricsDoc = serde_json::from_value(row.clone()).unwrap();
        let want = MetricsDoc {
            training: TrainingMetrics {
                n: 60,
                output_nlml: vec![1.5, -2.25],
                pairs: vec![PairFit {
                    pair: 0,
                    sigma_kappa: 0.01,
                    sigma_p: 0.002,
                    sigma_v: 0.03,
                    nlml_joint: -40.5,
                    nlml_aux: 3.0,
                    kappa_var: 0.0001,
                }],
                max_jitter: 0.0,
                sparse: true,
                imported: false,
                relations: Vec::new(),
                learned: Vec::new(),
            },
            seconds: 1.25,
            inducing: Some(20),
        };
        assert_eq!(doc, want);
        assert_eq!(serde_json::to_value(&doc).unwrap(), row);
        // A full GP's row has no `inducing`.
        let mut full = row.clone();
        full.as_object_mut().unwrap().remove("inducing");
        full["sparse"] = false.into();
        let doc: MetricsDoc = serde_json::from_value(full.clone()).unwrap();
        assert_eq!(doc.inducing, None);
        assert_eq!(serde_json::to_value(&doc).unwrap(), full);
        // The core's own fields stay required.
        let mut partial = row;
        partial.as_object_mut().unwrap().remove("max_jitter");
        assert!(serde_json::from_value::<MetricsDoc>(partial).is_err());
    }

    /// Reference: the rows written before the one sparse type (its fields
    /// `threshold`, `inducing`, `subset`, `seed`, as stored by the earlier
    /// `SparseChoice`) decode into the same settings, with the inducing
    /// inputs not optimised; a default seed is left out when written.
    #[test]
    fn sparse_settings_of_stored_rows_keep_decoding() {
        let old: SparseOptions =
            serde_json::from_str(r#"{"threshold": 60, "inducing": 12, "subset": 70, "seed": 4}"#)
                .unwrap();
        let want = SparseOptions {
            threshold: 60,
            inducing: 12,
            subset: 70,
            seed: 4,
            ..SparseOptions::default()
        };
        assert_eq!(old, want);
        assert!(!old.optimise_inducing);
        let seedless: SparseOptions =
            serde_json::from_str(r#"{"threshold": 400, "inducing": 250, "subset": 400}"#).unwrap();
        assert_eq!(seedless, SparseOptions::default());
        assert_eq!(
            serde_json::to_string(&seedless).unwrap(),
            r#"{"threshold":400,"inducing":250,"subset":400}"#
        );
        assert!(serde_json::from_str::<SparseOptions>(r#"{"inducng": 3}"#).is_err());
    }
}
