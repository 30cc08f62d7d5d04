//! Dynamics models: create (train as a job, or import hyperparameters),
//! read, predict one step or H steps.

use std::sync::Arc;

use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use chrono::{DateTime, Utc};
use nalgebra::DVector;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use uuid::Uuid;

use super::AppState;
use super::error::{ApiError, ApiResult, ErrorBody, core_invalid};
use super::extract::{ApiJson, ids, parse_id};
use super::jobs::JobDto;
use super::limits;
use super::options::{SigmaKappaDto, SparseDto, SparseShownDto};
use super::prediction::{GaussianDto, GaussianInputDto, MultiStepPrediction, rows_of};
use super::relations::{RelationDto, validate_list};
use super::{bounds, validate};
use crate::core::dynamics::{DeltaPrediction, DynamicsModel, PairFit, TrainOptions};
use crate::core::optimize::Budget;
use crate::core::relations::{Kappa, Method, Relation};
use crate::experiment::RelationReport;
use crate::jobs::JobKind;
use crate::jobs::models::{self, FittedParams, MetricsDoc, ModelRequest};
use crate::store::datasets::Dataset;
use crate::store::models::Model;

/// Default optimiser budget of model training.
const DEFAULT_MAX_ITERS: u64 = 150;
const DEFAULT_RESTARTS: usize = 3;

#[derive(Debug, Clone, Copy, Deserialize, Serialize, ToSchema, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum MethodDto {
    /// One GP per state change (PILCO).
    Standard,
    /// GPs for velocity changes; positions reconstructed by each pair's
    /// relation (default eq. 8: Δp = Δt v + (Δt/2) Δv + κ).
    Integral,
    /// GPs for position changes; velocities reconstructed by the inverse of
    /// each pair's relation (eq. 8: Δv = (2/Δt) Δp − 2v + κ).
    Derivative,
}

impl MethodDto {
    pub(crate) fn as_str(self) -> &'static str {
        match self {
            MethodDto::Standard => "standard",
            MethodDto::Integral => "integral",
            MethodDto::Derivative => "derivative",
        }
    }

    /// The core's method.
    pub(crate) fn core(self) -> Method {
        match self {
            MethodDto::Standard => Method::Standard,
            MethodDto::Integral => Method::Integral,
            MethodDto::Derivative => Method::Derivative,
        }
    }
}

/// Optimiser budget of training.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
pub struct TrainingDto {
    /// L-BFGS iterations (line searches) per GP output (default 150, at most 2000).
    pub max_iters: Option<u64>,
    /// Objective evaluations per GP output (default 2 × max_iters, at most 5000).
    pub max_evaluations: Option<u64>,
    /// Restarts after a line-search failure (default 3, at most 10).
    pub restarts: Option<usize>,
}

/// A sparse model may see this many times `max_training_points` transitions
/// (its cost is O(n M²), not O(n³)).
pub const SPARSE_POINTS_FACTOR: usize = 20;

/// SE-ARD hyperparameters of one GP output, in natural units.
#[derive(Debug, Clone, Deserialize, Serialize, ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
pub struct HyperparametersDto {
    /// ℓ_d, one per GP input dimension (see `gp_inputs` of a model: the
    /// non-angle states in index order, then sin and cos of each angle
    /// state, then the actions; PILCO's layout).
    pub lengthscales: Vec<f64>,
    /// α, the signal standard deviation.
    pub signal_std: f64,
    /// σ_ε, the noise standard deviation.
    pub noise_std: f64,
}

/// A new model of a dataset.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
pub struct CreateModel {
    #[serde(deserialize_with = "ids::one")]
    pub dataset_id: Uuid,
    pub method: MethodDto,
    /// (position, velocity) state-index pairs to reconstruct with; default:
    /// the dataset's pairs.
    pub pairs: Option<Vec<[usize; 2]>>,
    /// The relation of each pair (in `pairs` order), or one for all:
    /// `"trapezoid"` (eq. 8), `"semi_implicit_euler"`, `"euler"`,
    /// `"learned"`, `{"learned": {"states": […], "actions": […]}}` or
    /// `{"linear": {"state": [D], "action": [U], "change": [D]}}` (see
    /// the schema of one entry). Default: the dataset's relation of each
    /// pair (`trapezoid` where it has none). Not for `standard`.
    #[schema(example = json!(["semi_implicit_euler"]))]
    pub relations: Option<Vec<RelationDto>>,
    /// Σ_κ of the reconstructed states (default learned): `"learned"`,
    /// `{"variance": v}` or `{"variance": [v…]}` (fixed σ_κ², one for all
    /// or one per reconstructed state in increasing state index), or
    /// `{"factor": f}` (the learned σ_κ² times f). Deprecated:
    /// `{"fixed_std": [σ…]}`, `{"inflate": f}`. Not for `standard`.
    #[schema(example = json!({"variance": [1e-6]}))]
    pub sigma_kappa: Option<SigmaKappaDto>,
    pub sparse: Option<SparseDto>,
    pub training: Option<TrainingDto>,
    /// Train on these rollouts only (default: every rollout of the dataset now).
    #[serde(default, deserialize_with = "ids::optional_list")]
    pub rollout_ids: Option<Vec<Uuid>>,
    /// Import instead of training: one entry per GP-modelled state in
    /// increasing state index (for `integral` the velocities and states in
    /// no pair; for `derivative` the positions and the rest). Σ_κ must then
    /// be fixed, `{"variance": [v…]}`, for `integral`/`derivative`.
    pub hyperparameters: Option<Vec<HyperparametersDto>>,
}

/// One output's hyperparameters, as trained or imported.
#[derive(Debug, Serialize, ToSchema)]
pub struct OutputHyperDto {
    /// The state whose change this GP models.
    pub state: usize,
    pub state_name: String,
    pub lengthscales: Vec<f64>,
    pub signal_std: f64,
    pub noise_std: f64,
}

/// Σ_κ of one reconstructed state.
#[derive(Debug, Serialize, ToSchema)]
pub struct KappaDto {
    pub state: usize,
    pub state_name: String,
    /// σ_κ.
    pub std: f64,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct PairFitDto {
    pub pair: usize,
    pub sigma_kappa: f64,
    pub sigma_p: f64,
    pub sigma_v: f64,
    pub nlml_joint: f64,
    pub nlml_aux: f64,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ModelMetricsDto {
    /// Transitions the model is conditioned on.
    pub n: usize,
    /// Negative log marginal likelihood per GP output at the optimum.
    pub output_nlml: Vec<f64>,
    pub pairs: Vec<PairFitDto>,
    /// Largest jitter a Cholesky factor needed (0 if none).
    pub max_jitter: f64,
    /// Whether the model is sparse (FITC): it was given `sparse` and saw
    /// more than its threshold of transitions.
    pub sparse: bool,
    /// Inducing inputs a sparse model predicts with (M; fewer than asked
    /// if the data had fewer distinct inputs); absent for a full GP.
    pub inducing: Option<usize>,
    pub imported: bool,
    pub seconds: f64,
    /// Per reconstructed state: how its relation fits the training data —
    /// the residual's mean and std, the share of it the GP inputs explain
    /// (R² of a regression on them), σ_κ relative to the spread of the
    /// state's change, the residual a least-squares refit of the law would
    /// leave, and a learned relation's coefficients with standard errors.
    pub relations: Vec<RelationReport>,
    /// Every relation warning (empty when each relation fits the data),
    /// e.g. a trapezoid relation on a semi-implicit Euler plant.
    pub warnings: Vec<String>,
}

impl From<&PairFit> for PairFitDto {
    fn from(q: &PairFit) -> Self {
        Self {
            pair: q.pair,
            sigma_kappa: q.sigma_kappa,
            sigma_p: q.sigma_p,
            sigma_v: q.sigma_v,
            nlml_joint: q.nlml_joint,
            nlml_aux: q.nlml_aux,
        }
    }
}

impl ModelMetricsDto {
    /// The stored metrics as served: relations reported by the dataset's
    /// state `names`, with their warnings gathered.
    fn new(me: &MetricsDoc, names: &[String]) -> Self {
        let t = &me.training;
        Self {
            n: t.n,
            output_nlml: t.output_nlml.clone(),
            pairs: t.pairs.iter().map(PairFitDto::from).collect(),
            max_jitter: t.max_jitter,
            sparse: t.sparse,
            inducing: me.inducing,
            imported: t.imported,
            seconds: me.seconds,
            relations: RelationReport::all(&t.relations, &t.learned, names),
            warnings: RelationReport::warnings(&t.relations, names),
        }
    }
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ModelDto {
    pub id: Uuid,
    pub dataset_id: Uuid,
    pub method: String,
    /// `training`, `ready`, `failed` or `cancelled`.
    pub status: String,
    pub job_id: Option<Uuid>,
    pub error: Option<String>,
    pub pairs: Vec<[usize; 2]>,
    /// The relation of each pair as asked (empty for `standard`); a
    /// `learned` one's fit is in `metrics.relations`.
    pub relations: Vec<RelationDto>,
    pub rollout_ids: Vec<Uuid>,
    /// The sparse settings asked for (with their defaults filled in);
    /// whether the model went sparse is `metrics.sparse`.
    pub sparse: Option<SparseShownDto>,
    /// Names of the GP input dimensions, the order of `lengthscales`.
    pub gp_inputs: Vec<String>,
    /// Per GP-modelled state, once ready.
    pub hyperparameters: Option<Vec<OutputHyperDto>>,
    /// Per reconstructed state, once ready.
    pub sigma_kappa: Option<Vec<KappaDto>>,
    pub metrics: Option<ModelMetricsDto>,
    pub created_at: DateTime<Utc>,
    pub updated_at: DateTime<Utc>,
}

/// Answer to `POST /v1/models` when training was queued.
#[derive(Debug, Serialize, ToSchema)]
pub struct ModelAccepted {
    pub model: ModelDto,
    pub job: JobDto,
}

fn spec_of(m: &Model) -> ApiResult<ModelRequest> {
    serde_json::from_value(m.spec.clone())
        .map_err(|e| ApiError::internal(anyhow::anyhow!("model {} spec: {e}", m.id)))
}

fn fitted_of(m: &Model) -> ApiResult<Option<(FittedParams, MetricsDoc)>> {
    let (Some(p), Some(me)) = (&m.params, &m.metrics) else {
        return Ok(None);
    };
    let p = serde_json::from_value(p.clone())
        .map_err(|e| ApiError::internal(anyhow::anyhow!("model params: {e}")))?;
    let me = serde_json::from_value(me.clone())
        .map_err(|e| ApiError::internal(anyhow::anyhow!("model metrics: {e}")))?;
    Ok(Some((p, me)))
}

pub(crate) fn model_dto(m: Model, ds: &Dataset) -> ApiResult<ModelDto> {
    let req = spec_of(&m)?;
    let names = &ds.spec.state_names;
    let name = |i: usize| names.get(i).cloned().unwrap_or_else(|| format!("x{i}"));
    let fitted = fitted_of(&m)?;
    let (hyperparameters, sigma_kappa, metrics) = match fitted {
        Some((p, me)) => {
            let hs = p
                .modelled
                .iter()
                .zip(&p.hyper_log)
                .map(|(&state, h)| {
                    let a = h.len().saturating_sub(2);
                    OutputHyperDto {
                        state,
                        state_name: name(state),
                        lengthscales: h[..a].iter().map(|v| v.exp()).collect(),
                        signal_std: h.get(a).map_or(f64::NAN, |v| v.exp()),
                        noise_std: h.get(a + 1).map_or(f64::NAN, |v| v.exp()),
                    }
                })
                .collect();
            let ks = p
                .reconstructed
                .iter()
                .zip(&p.kappa_var)
                .map(|(&state, v)| KappaDto {
                    state,
                    state_name: name(state),
                    std: v.max(0.0).sqrt(),
                })
                .collect();
            let md = ModelMetricsDto::new(&me, names);
            (Some(hs), Some(ks), Some(md))
        }
        None => (None, None, None),
    };
    Ok(ModelDto {
        id: m.id,
        dataset_id: m.dataset_id,
        method: m.method.clone(),
        status: m.status().to_string(),
        job_id: m.job.id,
        error: m.job.error.clone().filter(|_| m.params.is_none()),
        pairs: req.pairs.iter().map(|&(p, v)| [p, v]).collect(),
        relations: req
            .to_spec()
            .and_then(|s| s.pair_relations())
            .map(|rs| {
                if req.method == "standard" {
                    Vec::new()
                } else {
                    rs.iter().map(RelationDto::from_core).collect()
                }
            })
            .unwrap_or_default(),
        rollout_ids: req.rollout_ids.clone(),
        sparse: req.sparse.map(SparseShownDto::from),
        gp_inputs: models::gp_input_names(&req, names),
        hyperparameters,
        sigma_kappa,
        metrics,
        created_at: m.created_at,
        updated_at: m.updated_at,
    })
}

/// Imported hyperparameters (PILCO `hyp` columns, log space) and Σ_κ (variances).
type Import = (Vec<Vec<f64>>, Vec<f64>);

impl CreateModel {
    /// The rule across fields the derive cannot state: an imported model
    /// (`hyperparameters`) is a full GP, so `sparse` is not with it (a
    /// `null` field is absent). Schema: the document's `CreateModel` is the
    /// derived fields `allOf` this `anyOf` ([`super::openapi`]).
    pub fn shape_schema() -> utoipa::openapi::schema::Schema {
        use utoipa::openapi::schema::{AnyOfBuilder, ObjectBuilder, Type};
        let without = |field: &str, description: &'static str| {
            ObjectBuilder::new()
                .description(Some(description))
                .property(field, ObjectBuilder::new().schema_type(Type::Null))
        };
        AnyOfBuilder::new()
            .item(without("hyperparameters", "Trained (sparse or full)"))
            .item(without("sparse", "A full GP (trained or imported)"))
            .build()
            .into()
    }

    /// The pairs' relations: the request's (one per pair or one for all),
    /// else the dataset's relation of each pair (trapezoid where none).
    fn relations(&self, ds: &Dataset, pairs: &[(usize, usize)]) -> ApiResult<Vec<Relation>> {
        match &self.relations {
            Some(_) if self.method == MethodDto::Standard => Err(ApiError::invalid(
                "invalid_spec",
                "relations: the standard method reconstructs nothing; omit relations",
            )),
            Some(list) => {
                validate_list("relations", list, pairs.len(), ds.state_dim, ds.action_dim)
            }
            None if self.method == MethodDto::Standard || ds.spec.relations.is_empty() => {
                Ok(Vec::new())
            }
            None => Ok(pairs
                .iter()
                .map(|p| {
                    ds.spec
                        .position_velocity_pairs
                        .iter()
                        .position(|q| q == p)
                        .and_then(|k| ds.spec.relations.get(k).cloned())
                        .unwrap_or(Relation::Trapezoid)
                })
                .collect()),
        }
    }

    /// Checks the request against the dataset into a [`ModelRequest`] plus,
    /// for an import, the hyperparameters (log space) and Σ_κ (variances).
    fn validate(
        &self,
        ds: &Dataset,
        rollout_ids: Vec<Uuid>,
        max_training_points: usize,
    ) -> ApiResult<(ModelRequest, Option<Import>)> {
        let sparse = match &self.sparse {
            None => None,
            Some(_) if self.hyperparameters.is_some() => {
                return Err(ApiError::invalid(
                    "invalid_spec",
                    "sparse: not available when importing hyperparameters (an imported model is a full GP); omit `sparse`",
                ));
            }
            Some(sp) => Some(sp.options(max_training_points)?),
        };
        let pairs: Vec<(usize, usize)> = match &self.pairs {
            Some(p) => p.iter().map(|&[a, b]| (a, b)).collect(),
            None => ds.spec.position_velocity_pairs.clone(),
        };
        if self.method != MethodDto::Standard && pairs.is_empty() {
            return Err(ApiError::invalid(
                "invalid_spec",
                format!(
                    "pairs: {} reconstruction needs at least one position-velocity pair (none given and the dataset has none)",
                    self.method.as_str()
                ),
            ));
        }
        let relations = self.relations(ds, &pairs)?;
        let kappa = match &self.sigma_kappa {
            None => Vec::new(),
            Some(dto) => dto.check("sigma_kappa")?,
        };
        if self.method == MethodDto::Standard && !kappa.is_empty() {
            return Err(ApiError::invalid(
                "invalid_spec",
                "sigma_kappa: the standard method reconstructs nothing; omit sigma_kappa",
            ));
        }
        let training = self.training.clone().unwrap_or(TrainingDto {
            max_iters: None,
            max_evaluations: None,
            restarts: None,
        });
        let max_iters = training.max_iters.unwrap_or(DEFAULT_MAX_ITERS);
        validate::limit(
            "training.max_iters",
            max_iters as usize,
            bounds::MAX_TRAIN_ITERS as usize,
        )?;
        let max_evaluations = training.max_evaluations.unwrap_or(2 * max_iters);
        validate::limit(
            "training.max_evaluations",
            max_evaluations as usize,
            bounds::MAX_TRAIN_EVALUATIONS as usize,
        )?;
        if max_iters == 0 || max_evaluations == 0 {
            return Err(ApiError::invalid(
                "invalid_value",
                "training: max_iters and max_evaluations must be at least 1",
            ));
        }
        let restarts = training.restarts.unwrap_or(DEFAULT_RESTARTS);
        validate::limit("training.restarts", restarts, bounds::MAX_TRAIN_RESTARTS)?;
        let budget = Budget {
            max_line_searches: max_iters,
            max_evaluations,
            max_restarts: restarts,
            ..TrainOptions::default().budget
        };
        let req = ModelRequest {
            pairs,
            kappa,
            sparse,
            relations,
            ..ModelRequest::new(self.method.core(), ds, rollout_ids, &budget)
        };
        let spec = req.to_spec().map_err(|e| core_invalid("model", e))?;
        // The pairs, Σ_κ and the rest first; what is left is the relations'.
        let mut bare = spec.clone();
        bare.relations.clear();
        bare.validate().map_err(|e| core_invalid("model", e))?;
        let structure = spec.validate().map_err(|e| core_invalid("relations", e))?;

        let import = match &self.hyperparameters {
            None => None,
            Some(hs) => {
                let e = structure.n_modelled();
                let a = structure.gp_input_dim();
                if hs.len() != e {
                    return Err(ApiError::invalid(
                        "invalid_shape",
                        format!(
                            "hyperparameters: has {} entries, the {} model has {e} GP outputs (states {:?})",
                            hs.len(),
                            req.method,
                            structure.modelled
                        ),
                    ));
                }
                let mut logs = Vec::with_capacity(e);
                for (k, h) in hs.iter().enumerate() {
                    let f = |n: &str| format!("hyperparameters[{k}].{n}");
                    if h.lengthscales.len() != a {
                        return Err(ApiError::invalid(
                            "invalid_shape",
                            format!(
                                "{}: has {} values, the GP input has {a} dimensions",
                                f("lengthscales"),
                                h.lengthscales.len()
                            ),
                        ));
                    }
                    let mut v = Vec::with_capacity(a + 2);
                    for (d, &l) in h.lengthscales.iter().enumerate() {
                        v.push(validate::positive(&format!("{}[{d}]", f("lengthscales")), l)?.ln());
                    }
                    v.push(validate::positive(&f("signal_std"), h.signal_std)?.ln());
                    v.push(validate::positive(&f("noise_std"), h.noise_std)?.ln());
                    logs.push(v);
                }
                let f = structure.n_reconstructed();
                let fixed: Option<Vec<f64>> = req
                    .kappa
                    .iter()
                    .map(|k| match k {
                        Kappa::Variance(v) => Some(*v),
                        _ => None,
                    })
                    .collect();
                let kappa_var = match fixed {
                    _ if f == 0 => Vec::new(),
                    Some(v) if v.len() == f => v,
                    Some(v) if v.len() == 1 => vec![v[0]; f],
                    Some(v) if !v.is_empty() => {
                        return Err(ApiError::invalid(
                            "invalid_shape",
                            format!(
                                "sigma_kappa.variance: has {} values, the model reconstructs {f} states",
                                v.len()
                            ),
                        ));
                    }
                    _ => {
                        return Err(ApiError::invalid(
                            "invalid_spec",
                            "sigma_kappa: fixed variances ({\"variance\": [v…]}) are required when importing hyperparameters for a reconstructing method",
                        ));
                    }
                };
                Some((logs, kappa_var))
            }
        };
        Ok((req, import))
    }
}

#[utoipa::path(post, path = "/v1/models", tag = "models",
    request_body = CreateModel,
    responses(
        (status = 202, description = "Training queued", body = ModelAccepted),
        (status = 201, description = "Imported from the given hyperparameters", body = ModelDto),
        (status = 404, description = "Unknown dataset or rollout", body = ErrorBody),
        (status = 422, body = ErrorBody),
    ))]
pub async fn create_model(
    State(app): State<AppState>,
    ApiJson(body): ApiJson<CreateModel>,
) -> ApiResult<Response> {
    let ds = app.store.get_dataset(body.dataset_id).await?;
    // Snapshot the training rollouts now, so later uploads do not change the model.
    let all = app.store.list_rollouts(ds.id).await?;
    let rollout_ids: Vec<Uuid> = match &body.rollout_ids {
        Some(ids) => {
            for (i, id) in ids.iter().enumerate() {
                if !all.iter().any(|r| r.id == *id) {
                    return Err(ApiError::NotFound {
                        what: "rollout",
                        id: format!("{id} (rollout_ids[{i}]) in dataset {}", ds.id),
                    });
                }
            }
            ids.clone()
        }
        None => all.iter().map(|r| r.id).collect(),
    };
    let n: usize = all
        .iter()
        .filter(|r| rollout_ids.contains(&r.id))
        .map(|r| r.n_transitions)
        .sum();
    let (req, import) = body.validate(&ds, rollout_ids, app.config.max_training_points)?;
    if n < 2 {
        return Err(ApiError::invalid(
            "not_enough_data",
            format!(
                "dataset_id: the model would see {n} transitions; at least 2 are needed (upload rollouts first)"
            ),
        ));
    }
    match req.sparse {
        // Above the threshold only the subset (≤ max_training_points) gets a full GP.
        Some(sp) if n > sp.threshold => validate::limit(
            "training points (transitions) of a sparse model",
            n,
            app.config
                .max_training_points
                .saturating_mul(SPARSE_POINTS_FACTOR),
        )?,
        _ => validate::limit(
            "training points (transitions)",
            n,
            app.config.max_training_points,
        )?,
    }
    let spec_json = serde_json::to_value(&req).map_err(ApiError::internal)?;

    match import {
        Some((hyper_log, kappa_var)) => {
            let data = app
                .store
                .load_transitions(ds.id, Some(&req.rollout_ids))
                .await?;
            let r2 = req.clone();
            let built = tokio::task::spawn_blocking(move || {
                models::import(&r2, &data, hyper_log, kappa_var)
            })
            .await
            .map_err(ApiError::internal)?
            .map_err(|e| core_invalid("hyperparameters", e))?;
            let (model, params) = built;
            let metrics = MetricsDoc::from_model(&model, 0.0);
            let mut tx = app.store.begin_write().await?;
            let id = crate::store::models::insert_tx(
                &mut tx,
                ds.id,
                &req.method,
                &spec_json,
                Some(&serde_json::to_value(&params).map_err(ApiError::internal)?),
                Some(&serde_json::to_value(&metrics).map_err(ApiError::internal)?),
                None,
            )
            .await?;
            tx.commit().await.map_err(crate::store::StoreError::from)?;
            app.models.put(id, Arc::new(model));
            let m = app.store.get_model(id).await?;
            Ok((StatusCode::CREATED, Json(model_dto(m, &ds)?)).into_response())
        }
        None => {
            let (m, job) = super::jobs::create_with_job(
                &app,
                JobKind::TrainModel,
                "model_id",
                async |tx: &mut crate::store::WriteTx| {
                    crate::store::models::insert_tx(
                        tx,
                        ds.id,
                        &req.method,
                        &spec_json,
                        None,
                        None,
                        None,
                    )
                    .await
                },
                crate::store::models::set_job_tx,
                crate::store::models::get_tx,
            )
            .await?;
            Ok((
                StatusCode::ACCEPTED,
                Json(ModelAccepted {
                    model: model_dto(m, &ds)?,
                    job: job.into(),
                }),
            )
                .into_response())
        }
    }
}

#[utoipa::path(get, path = "/v1/models/{id}", tag = "models",
    params(("id" = Uuid, Path, description = "Model id")),
    responses((status = 200, body = ModelDto), (status = 404, body = ErrorBody)))]
pub async fn get_model(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<ModelDto>> {
    let id = parse_id("model", &id)?;
    let m = app.store.get_model(id).await?;
    let ds = app.store.get_dataset(m.dataset_id).await?;
    Ok(Json(model_dto(m, &ds)?))
}

/// The ready model `id`, from the cache or rebuilt from the store.
pub(crate) async fn load_model(app: &AppState, id: Uuid) -> ApiResult<(Arc<DynamicsModel>, Model)> {
    let m = app.store.get_model(id).await?;
    if let Some(cached) = app.models.get(id) {
        return Ok((cached, m));
    }
    let Some((params, metrics)) = fitted_of(&m)? else {
        return Err(ApiError::Conflict(format!(
            "model {id} is not ready (status {})",
            m.status()
        )));
    };
    let req = spec_of(&m)?;
    let data = app
        .store
        .load_transitions(m.dataset_id, Some(&req.rollout_ids))
        .await?;
    let model =
        tokio::task::spawn_blocking(move || models::rebuild(&req, &params, &metrics, &data))
            .await
            .map_err(ApiError::internal)?
            .map_err(|e| ApiError::internal(anyhow::anyhow!("rebuilding model {id}: {e}")))?;
    let model = Arc::new(model);
    app.models.put(id, model.clone());
    Ok((model, m))
}

/// Either one step from a Gaussian over (state, action) (`input`), or H
/// steps from a Gaussian state (`initial`, `horizon`) under a policy
/// (`policy_id`) or an open-loop action sequence (`actions`, H rows).
#[derive(Debug, Deserialize, ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
pub struct PredictRequest {
    /// Joint Gaussian over [x_t; u_t] (D + U).
    #[schema(value_type = Option<GaussianInputDto>)]
    pub input: Option<GaussianDto>,
    /// Gaussian over x_0 (D).
    #[schema(value_type = Option<GaussianInputDto>)]
    pub initial: Option<GaussianDto>,
    /// H ≥ 1 (at most `--max-horizon`, default 500); with `initial`.
    pub horizon: Option<usize>,
    #[serde(default, deserialize_with = "ids::optional")]
    pub policy_id: Option<Uuid>,
    pub actions: Option<Vec<Vec<f64>>>,
}

impl PredictRequest {
    /// "`input` alone (one step), or `initial` and `horizon` with
    /// `policy_id` or `actions` (H steps)" as JSON Schema: the document's
    /// `PredictRequest` is the derived fields `allOf` this `oneOf`
    /// ([`super::openapi`]); a field given as `null` is absent, as for
    /// serde. [`predict`] refuses every other combination with a 422.
    pub fn shape_schema() -> utoipa::openapi::schema::Schema {
        use utoipa::openapi::schema::{ObjectBuilder, OneOfBuilder, Type};
        let is = |t: Type| ObjectBuilder::new().schema_type(t);
        let h_steps = |description: &'static str, with: &str, without: &str| {
            ObjectBuilder::new()
                .description(Some(description))
                .property("initial", is(Type::Object))
                .property("horizon", is(Type::Integer))
                .property(
                    with,
                    is(if with == "actions" {
                        Type::Array
                    } else {
                        Type::String
                    }),
                )
                .property("input", is(Type::Null))
                .property(without, is(Type::Null))
                .required("initial")
                .required("horizon")
                .required(with)
        };
        OneOfBuilder::new()
            .item(
                ObjectBuilder::new()
                    .description(Some("One step"))
                    .property("input", is(Type::Object))
                    .property("initial", is(Type::Null))
                    .property("horizon", is(Type::Null))
                    .property("policy_id", is(Type::Null))
                    .property("actions", is(Type::Null))
                    .required("input"),
            )
            .item(h_steps("H steps under a policy", "policy_id", "actions"))
            .item(h_steps(
                "H steps of an open-loop action sequence",
                "actions",
                "policy_id",
            ))
            .build()
            .into()
    }
}

/// One-step prediction.
#[derive(Debug, Serialize, ToSchema)]
pub struct OneStepPrediction {
    /// Δ = x_{t+1} − x_t.
    pub delta: GaussianDto,
    pub next_state: GaussianDto,
    /// cov(input)⁻¹ cov(input, Δ), (D + U) × D (PILCO's convention).
    pub input_output_cov: Vec<Vec<f64>>,
}

#[derive(Debug, Serialize, ToSchema)]
#[serde(untagged)]
pub enum PredictResponse {
    OneStep(OneStepPrediction),
    MultiStep(MultiStepPrediction),
}

impl OneStepPrediction {
    /// The response form of [`DynamicsModel::predict_delta`]'s step.
    fn from_core(p: &DeltaPrediction) -> Self {
        Self {
            delta: GaussianDto::from_core(&p.delta),
            next_state: GaussianDto::from_core(&p.next_state),
            input_output_cov: rows_of(&p.input_output_cov),
        }
    }
}

#[utoipa::path(post, path = "/v1/models/{id}/predict", tag = "models",
    params(("id" = Uuid, Path, description = "Model id")),
    request_body = PredictRequest,
    responses(
        (status = 200, body = PredictResponse),
        (status = 404, body = ErrorBody),
        (status = 409, description = "Model not ready", body = ErrorBody),
        (status = 422, body = ErrorBody),
    ))]
pub async fn predict(
    State(app): State<AppState>,
    Path(id): Path<String>,
    ApiJson(body): ApiJson<PredictRequest>,
) -> ApiResult<Json<PredictResponse>> {
    let id = parse_id("model", &id)?;
    let slot = app.heavy.try_slot()?;
    let (model, _) = load_model(&app, id).await?;
    let d = model.structure().state_dim;
    let u = model.structure().action_dim;
    match (&body.input, &body.initial) {
        (Some(input), None) => {
            if body.horizon.is_some() || body.policy_id.is_some() || body.actions.is_some() {
                return Err(ApiError::invalid(
                    "invalid_shape",
                    "input: a one-step prediction takes only `input`; horizon, policy_id and actions go with `initial`",
                ));
            }
            let g = input.validate("input", d + u, "the model (state_dim + action_dim)")?;
            let out = limits::compute(slot, move |_| model.predict_delta(&g))
                .await?
                .map_err(|e| core_invalid("input", e))?;
            Ok(Json(PredictResponse::OneStep(
                OneStepPrediction::from_core(&out),
            )))
        }
        (None, Some(initial)) => {
            let x0 = initial.validate("initial", d, "the model (state_dim)")?;
            let horizon = body.horizon.ok_or_else(|| {
                ApiError::invalid("invalid_shape", "horizon: required with `initial`")
            })?;
            validate::at_least_one("horizon", horizon)?;
            validate::limit("horizon", horizon, app.config.max_horizon)?;
            match (&body.actions, body.policy_id) {
                (Some(actions), None) => {
                    let a = validate::rows(
                        "actions",
                        actions,
                        Some(horizon),
                        u,
                        "the model (action_dim)",
                    )?;
                    let acts: Vec<DVector<f64>> = (0..a.rows)
                        .map(|i| DVector::from_column_slice(a.row(i)))
                        .collect();
                    let steps = limits::compute(slot, move |cancel| {
                        model.predict_open_loop_until(&x0, &acts, cancel)
                    })
                    .await?
                    .map_err(|e| core_invalid("initial", e))?;
                    Ok(Json(PredictResponse::MultiStep(MultiStepPrediction {
                        steps: steps.iter().map(GaussianDto::from_core).collect(),
                        actions: None,
                        cost: None,
                        cost_std: None,
                    })))
                }
                (None, Some(policy_id)) => {
                    let out = super::policies::predict_under_policy(
                        &app, slot, model, policy_id, x0, horizon,
                    )
                    .await?;
                    Ok(Json(PredictResponse::MultiStep(out)))
                }
                (Some(_), Some(_)) => Err(ApiError::invalid(
                    "invalid_shape",
                    "actions: give actions or policy_id, not both",
                )),
                (None, None) => Err(ApiError::invalid(
                    "invalid_shape",
                    "policy_id: an H-step prediction needs a policy_id or an actions sequence",
                )),
            }
        }
        (Some(_), Some(_)) => Err(ApiError::invalid(
            "invalid_shape",
            "input: give input (one step) or initial (H steps), not both",
        )),
        (None, None) => Err(ApiError::invalid(
            "invalid_shape",
            "input: give input (one step) or initial (H steps)",
        )),
    }
}

/// Filters and paging of `GET /v1/models`.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ModelQuery {
    /// Only models of this dataset.
    #[param(value_type = Option<Uuid>)]
    pub dataset_id: Option<String>,
    /// Only models of this method.
    pub method: Option<MethodDto>,
    /// At most this many items (1 to 1000, default 100).
    pub limit: Option<i64>,
    /// `next_cursor` of the previous page.
    #[param(schema_with = super::list::cursor_schema)]
    pub cursor: Option<String>,
}

#[utoipa::path(get, path = "/v1/models", tag = "models", params(ModelQuery),
    responses((status = 200, description = "Models, newest first", body = super::list::List<ModelDto>)))]
pub async fn list_models(
    State(app): State<AppState>,
    super::extract::ApiQuery(q): super::extract::ApiQuery<ModelQuery>,
) -> ApiResult<Json<super::list::List<ModelDto>>> {
    let page = super::list::page_request(q.limit, q.cursor.as_deref())?;
    let dataset = super::list::id_filter("dataset_id", q.dataset_id.as_deref())?;
    let models = app
        .store
        .list_models(dataset, q.method.map(MethodDto::as_str), &page)
        .await?;
    let mut datasets = std::collections::HashMap::new();
    for m in &models.items {
        if let std::collections::hash_map::Entry::Vacant(e) = datasets.entry(m.dataset_id) {
            e.insert(app.store.get_dataset(m.dataset_id).await?);
        }
    }
    Ok(Json(super::list::List::of(models, |m| {
        let ds = &datasets[&m.dataset_id];
        model_dto(m, ds)
    })?))
}

#[utoipa::path(delete, path = "/v1/models/{id}", tag = "models",
    params(("id" = Uuid, Path, description = "Model id")),
    responses(
        (status = 204, description = "Deleted with its policies and finished jobs"),
        (status = 404, body = ErrorBody),
        (status = 409, description = "An unfinished job uses it (the message names the job)", body = ErrorBody),
    ))]
pub async fn delete_model(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    let id = parse_id("model", &id)?;
    app.store.delete_model(id).await?;
    app.models.remove(id);
    Ok(StatusCode::NO_CONTENT)
}

crate::objects_only!(TrainingDto, serialize: HyperparametersDto, CreateModel, PredictRequest);
