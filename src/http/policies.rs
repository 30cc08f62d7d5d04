//! Policies: optimise (a job), read, act; and H-step prediction under a policy.

use std::sync::Arc;

use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use uuid::Uuid;

use super::AppState;
use super::datasets::ActionBoundDto;
use super::error::core_invalid;
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::{ApiJson, ids, parse_id};
use super::jobs::JobDto;
use super::prediction::{GaussianDto, MultiStepPrediction};
use super::{bounds, validate};
use crate::core::cost::CostSpec;
use crate::core::dynamics::DynamicsModel;
use crate::core::moments::Gaussian;
use crate::core::optimize::BudgetLimits;
use crate::core::policy::PolicyKind;
use crate::core::propagate::Propagator;
use crate::jobs::JobKind;
use crate::jobs::policies::{
    CostDoc, OptimizePayload, PolicyDoc, PolicyInit, PolicySummary, build_cost, initial_policy,
};
use crate::sim::PolicyClass;
use crate::store::policies::Policy;

/// The structure of a new policy.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
pub struct PolicySpecDto {
    /// `rbf` (PILCO's RBF network) or `linear` (u = W z + b).
    #[serde(rename = "type")]
    #[schema(example = "rbf")]
    pub kind: PolicyKindDto,
    /// Number of RBF centres (rbf only; default 10).
    pub centres: Option<usize>,
    /// Seed of the random initial parameters (default 1).
    #[serde(default, deserialize_with = "crate::http::wire::seed")]
    pub seed: Option<u64>,
}

/// A policy's kind: `rbf` (PILCO's RBF network) or `linear` (u = W z + b).
#[derive(Debug, Clone, Copy, Deserialize, Serialize, ToSchema, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum PolicyKindDto {
    Rbf,
    Linear,
}

impl From<PolicyKindDto> for PolicyKind {
    fn from(k: PolicyKindDto) -> Self {
        match k {
            PolicyKindDto::Rbf => PolicyKind::Rbf,
            PolicyKindDto::Linear => PolicyKind::Linear,
        }
    }
}

impl From<PolicyKind> for PolicyKindDto {
    fn from(k: PolicyKind) -> Self {
        match k {
            PolicyKind::Rbf => PolicyKindDto::Rbf,
            PolicyKind::Linear => PolicyKindDto::Linear,
        }
    }
}

/// A cost over the state (MATH.md §5). Every cost but `quadratic` lies in
/// [0, 1]; angles are compared modulo 2π.
///
/// - `saturating`: 1 − exp(−½ δᵀ W δ / width²), δ_i = x_i − x*_i for a
///   non-angle state and, for an angle state (default: the dataset's
///   angles), its chord (sin θ − sin θ*, cos θ − cos θ*), of squared length
///   2 − 2 cos(θ − θ*) ≈ (θ − θ*)². `weights` (PILCO's W) defaults to the
///   identity; give a diagonal (D numbers ≥ 0) or a D × D symmetric PSD
///   matrix (an angle's weight on the diagonal only); a zero weight leaves
///   a state out, so `[0, 1]` is a cost on the second state alone;
/// - `pole_tip`: saturating on the distance of a pole's tip (length
///   `length`, angle state `angle`, 0 hanging down, optional cart position
///   `base`) from its position at `target` (PILCO's cart-pole loss);
/// - `quadratic`: (x − x*)ᵀ W (x − x*), W symmetric PSD (D × D);
/// - `pendulum`: (1 − cos(θ − upright))/2 of angle state `angle` (default
///   the first angle): 0 at `upright`, 1 opposite it. `upright` defaults to
///   π (the paper's pendulum, θ = 0 hanging down); give 0 for a plant with
///   θ = 0 upright (the common RL benchmark's).
// The request's cost has the shape of the stored one (`jobs::policies::
// CostDoc`) on purpose but is a type of its own: its fields are optional
// where the server fills defaults from the dataset (angles, the pendulum's
// angle and upright), its weights take a diagonal or a matrix, and it
// carries the document's schema; `optimize` checks it and converts it once.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(
    remote = "Self",
    tag = "type",
    rename_all = "snake_case",
    deny_unknown_fields
)]
pub enum CostDto {
    Saturating {
        target: Vec<f64>,
        width: f64,
        angles: Option<Vec<usize>>,
        /// W: D numbers (a diagonal) or D rows of D numbers; default I.
        #[schema(example = json!([0.0, 1.0]))]
        weights: Option<CostWeightsDto>,
    },
    PoleTip {
        target: Vec<f64>,
        width: f64,
        angle: usize,
        base: Option<usize>,
        length: f64,
    },
    Quadratic {
        target: Vec<f64>,
        weights: Vec<Vec<f64>>,
    },
    Pendulum {
        angle: Option<usize>,
        /// The angle of zero cost (default π).
        upright: Option<f64>,
    },
}

/// The saturating cost's W: a diagonal or a full matrix.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum CostWeightsDto {
    Diagonal(Vec<f64>),
    Matrix(Vec<Vec<f64>>),
}

/// Optimiser budget.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
pub struct BudgetDto {
    /// L-BFGS iterations (line searches), default 50, at most 1000.
    pub line_searches: Option<u64>,
    /// Objective evaluations, default 3 × line_searches, at most 3000.
    pub evaluations: Option<u64>,
    /// Restarts after a failed line search, default 3, at most 20.
    pub restarts: Option<usize>,
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
pub struct OptimizePolicyRequest {
    #[serde(deserialize_with = "ids::one")]
    pub model_id: Uuid,
    pub policy: PolicySpecDto,
    pub cost: CostDto,
    /// x_0 ~ N(mean, cov) over the state (D).
    #[schema(value_type = super::prediction::GaussianInputDto)]
    pub initial: GaussianDto,
    /// H ≥ 1, the number of predicted steps J(ψ) sums over (at most
    /// `--max-horizon`, default 500).
    pub horizon: usize,
    pub budget: Option<BudgetDto>,
    /// Start from this policy's parameters (same structure) instead of random ones.
    #[serde(default, deserialize_with = "ids::optional")]
    pub warm_start_policy_id: Option<Uuid>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct OptimizeAccepted {
    pub job: JobDto,
}

/// What a policy was made with, and the optimiser's and the prediction's
/// summary.
#[derive(Debug, Serialize, ToSchema)]
pub struct PolicySummaryDto {
    /// The cost it minimises, as stored (every default filled in, e.g. the
    /// pendulum cost's `upright`; a weighted saturating cost shows its W
    /// in the (sin, cos) layout as `weights`).
    #[schema(value_type = Object)]
    pub cost: serde_json::Value,
    /// The start distribution x_0 ~ N(mean, cov) J sums from.
    pub initial: GaussianDto,
    pub horizon: usize,
    /// Wall-clock seconds of the optimisation (absent for policies stored
    /// before it was recorded).
    pub optimise_seconds: Option<f64>,
    /// Set when the start distribution itself is the optimum (it costs
    /// ≈ 0 without moving: E[c(x_0)] ≤ 0.01 and J ≤ 0.01 H), so the
    /// optimisation had nothing to achieve: usually a cost whose target is
    /// the start (e.g. a pendulum cost's `upright` at the hanging angle).
    pub note: Option<String>,
    /// E[c(x_t)], t = 0 … H, predicted under the model.
    pub predicted_cost: Vec<f64>,
    /// J = Σ_{t=1..H} E[c(x_t)].
    pub value: f64,
    /// J of the starting parameters.
    pub initial_value: f64,
    pub evaluations: u64,
    pub line_searches: u64,
    pub restarts: usize,
    /// Why the optimiser stopped.
    pub stop: String,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct PolicyDto {
    pub id: Uuid,
    pub model_id: Option<Uuid>,
    pub job_id: Option<Uuid>,
    #[serde(rename = "type")]
    pub kind: PolicyKindDto,
    pub state_dim: usize,
    pub action_dim: usize,
    pub angle_states: Vec<usize>,
    pub action_bounds: Option<Vec<ActionBoundDto>>,
    /// RBF centres (0 for linear).
    pub n_centres: usize,
    /// ψ in the policy's documented order.
    pub params: Vec<f64>,
    pub summary: Option<PolicySummaryDto>,
    pub created_at: DateTime<Utc>,
}

fn doc_of(p: &Policy) -> ApiResult<PolicyDoc> {
    serde_json::from_value(p.params.clone())
        .map_err(|e| ApiError::internal(anyhow::anyhow!("policy {}: {e}", p.id)))
}

fn summary_of(p: &Policy) -> ApiResult<Option<PolicySummary>> {
    p.summary
        .clone()
        .map(serde_json::from_value)
        .transpose()
        .map_err(|e| ApiError::internal(anyhow::anyhow!("policy {} summary: {e}", p.id)))
}

fn policy_dto(p: Policy) -> ApiResult<PolicyDto> {
    let doc = doc_of(&p)?;
    let summary = summary_of(&p)?.map(|s| PolicySummaryDto {
        cost: serde_json::to_value(&s.cost).unwrap_or_default(),
        initial: GaussianDto {
            mean: s.initial_mean.clone(),
            cov: s.initial_cov.clone(),
        },
        horizon: s.horizon,
        optimise_seconds: s.seconds,
        note: s.note.clone(),
        predicted_cost: s.predicted_cost,
        value: s.value,
        initial_value: s.initial_value,
        evaluations: s.evaluations,
        line_searches: s.line_searches,
        restarts: s.restarts,
        stop: s.stop,
    });
    Ok(PolicyDto {
        id: p.id,
        model_id: p.model_id,
        job_id: p.job_id,
        kind: doc.kind.into(),
        state_dim: doc.state_dim,
        action_dim: doc.action_dim,
        angle_states: doc.angles,
        action_bounds: doc.action_bounds.map(ActionBoundDto::shown),
        n_centres: doc.n_centres,
        params: doc.params,
        summary,
        created_at: p.created_at,
    })
}

/// Checks that a cost's state index `s` names one of the dataset's angle
/// states (a cost of sin/cos of a state that is not an angle is an error).
fn angle_state(field: &str, s: usize, d: usize, angles: &[usize]) -> ApiResult<usize> {
    if s >= d {
        return Err(ApiError::invalid(
            "invalid_spec",
            format!("{field}: state {s} does not exist (state_dim is {d})"),
        ));
    }
    if !angles.contains(&s) {
        return Err(ApiError::invalid(
            "invalid_spec",
            format!(
                "{field}: state {s} is not an angle state of the dataset (angle_states {angles:?})"
            ),
        ));
    }
    Ok(s)
}

/// Checks a cost against D states, `angles` the dataset's angle states.
pub(crate) fn validate_cost(c: &CostDto, d: usize, angles: &[usize]) -> ApiResult<CostDoc> {
    let doc = match c {
        CostDto::Saturating {
            target,
            width,
            angles: a,
            weights,
        } => {
            let t = validate::vector("cost.target", target, d, "the model (state_dim)")?;
            if let Some(a) = a {
                for (i, &s) in a.iter().enumerate() {
                    angle_state(&format!("cost.angles[{i}]"), s, d, angles)?;
                    if a[..i].contains(&s) {
                        return Err(ApiError::invalid(
                            "invalid_value",
                            format!("cost.angles[{i}]: state {s} listed twice"),
                        ));
                    }
                }
            }
            let width = validate::positive("cost.width", *width)?;
            let angles = a.clone().unwrap_or_else(|| angles.to_vec());
            match weights {
                None => CostDoc::Saturating {
                    target: target.clone(),
                    width,
                    angles,
                    map: None,
                    weights: None,
                },
                Some(w) => {
                    let w = match w {
                        CostWeightsDto::Diagonal(v) => {
                            let v = validate::vector(
                                "cost.weights",
                                v,
                                d,
                                "the model (state_dim, a diagonal)",
                            )?;
                            if let Some(i) = v.iter().position(|x| *x < 0.0) {
                                return Err(ApiError::invalid(
                                    "invalid_value",
                                    format!(
                                        "cost.weights[{i}]: a weight must be ≥ 0, got {}",
                                        v[i]
                                    ),
                                ));
                            }
                            nalgebra::DMatrix::from_diagonal(&v)
                        }
                        CostWeightsDto::Matrix(rows) => {
                            validate::covariance("cost.weights", rows, d)?
                        }
                    };
                    let spec = CostSpec::saturating_with_state_weights(t, width, angles, &w)
                        .map_err(|e| core_invalid("cost.weights", e))?;
                    CostDoc::from_spec(&spec)
                }
            }
        }
        CostDto::PoleTip {
            target,
            width,
            angle,
            base,
            length,
        } => {
            validate::vector("cost.target", target, d, "the model (state_dim)")?;
            angle_state("cost.angle", *angle, d, angles)?;
            if let Some(b) = base
                && (*b >= d || angles.contains(b))
            {
                return Err(ApiError::invalid(
                    "invalid_value",
                    format!("cost.base: state {b} must be a non-angle state below state_dim {d}"),
                ));
            }
            CostDoc::PoleTip {
                target: target.clone(),
                width: validate::positive("cost.width", *width)?,
                angle: *angle,
                base: *base,
                length: validate::positive("cost.length", *length)?,
            }
        }
        CostDto::Quadratic { target, weights } => {
            validate::vector("cost.target", target, d, "the model (state_dim)")?;
            let w = validate::covariance("cost.weights", weights, d)?;
            CostDoc::Quadratic {
                target: target.clone(),
                weights: super::prediction::rows_of(&w),
            }
        }
        CostDto::Pendulum { angle, upright } => {
            let angle = match angle {
                Some(a) => angle_state("cost.angle", *a, d, angles)?,
                None => *angles.first().ok_or_else(|| {
                    ApiError::invalid(
                        "invalid_spec",
                        "cost.angle: the dataset has no angle state; give cost.angle",
                    )
                })?,
            };
            CostDoc::Pendulum {
                angle,
                upright: match upright {
                    Some(a) => validate::number("cost.upright", *a)?,
                    None => std::f64::consts::PI,
                },
            }
        }
    };
    build_cost(&doc, d).map_err(|e| core_invalid("cost", e))?;
    Ok(doc)
}

#[utoipa::path(post, path = "/v1/policies/optimize", tag = "policies",
    request_body = OptimizePolicyRequest,
    responses(
        (status = 202, description = "Optimisation queued; the job's result names the policy", body = OptimizeAccepted),
        (status = 404, body = ErrorBody), (status = 409, description = "Model not ready", body = ErrorBody),
        (status = 422, body = ErrorBody),
    ))]
pub async fn optimize(
    State(app): State<AppState>,
    ApiJson(body): ApiJson<OptimizePolicyRequest>,
) -> ApiResult<(StatusCode, Json<OptimizeAccepted>)> {
    let m = app.store.get_model(body.model_id).await?;
    if m.params.is_none() {
        return Err(ApiError::Conflict(format!(
            "model {}: not ready (status {})",
            m.id,
            m.status()
        )));
    }
    let ds = app.store.get_dataset(m.dataset_id).await?;
    let (d, u) = (ds.state_dim, ds.action_dim);
    if u == 0 {
        return Err(ApiError::invalid(
            "invalid_spec",
            "model_id: the dataset has no actions to control",
        ));
    }
    let x0 = body
        .initial
        .validate("initial", d, "the model (state_dim)")?;
    validate::at_least_one("horizon", body.horizon)?;
    validate::limit("horizon", body.horizon, app.config.max_horizon)?;
    let cost = validate_cost(&body.cost, d, &ds.spec.angle_states)?;
    let b = body.budget.clone().unwrap_or(BudgetDto {
        line_searches: None,
        evaluations: None,
        restarts: None,
    });
    let line_searches = b.line_searches.unwrap_or(50);
    validate::limit(
        "budget.line_searches",
        line_searches as usize,
        bounds::MAX_POLICY_LINE_SEARCHES as usize,
    )?;
    let evaluations = b.evaluations.unwrap_or(3 * line_searches);
    validate::limit(
        "budget.evaluations",
        evaluations as usize,
        bounds::MAX_POLICY_EVALUATIONS as usize,
    )?;
    let restarts = b.restarts.unwrap_or(3);
    validate::limit("budget.restarts", restarts, bounds::MAX_POLICY_RESTARTS)?;
    if line_searches == 0 || evaluations == 0 {
        return Err(ApiError::invalid(
            "invalid_value",
            "budget: line_searches and evaluations must be ≥ 1",
        ));
    }
    let kind = PolicyKind::from(body.policy.kind);
    let n_centres = body.policy.centres.unwrap_or(10);
    if kind == PolicyKind::Rbf {
        validate::at_least_one("policy.centres", n_centres)?;
        validate::limit("policy.centres", n_centres, bounds::MAX_CENTRES)?;
    }
    let start = match body.warm_start_policy_id {
        Some(pid) => {
            let p = app.store.get_policy(pid).await?;
            let doc = doc_of(&p)?;
            if doc.kind != kind
                || doc.state_dim != d
                || doc.action_dim != u
                || (kind == PolicyKind::Rbf && doc.n_centres != n_centres)
            {
                return Err(ApiError::invalid(
                    "invalid_spec",
                    format!(
                        "warm_start_policy_id: policy {pid} is {} with {} centres over D = {}, U = {}; the request asks for {} with {n_centres} centres over D = {d}, U = {u}",
                        doc.kind.as_str(),
                        doc.n_centres,
                        doc.state_dim,
                        doc.action_dim,
                        kind.as_str()
                    ),
                ));
            }
            doc
        }
        None => {
            let init = PolicyInit {
                class: match kind {
                    PolicyKind::Rbf => PolicyClass::Rbf { centres: n_centres },
                    PolicyKind::Linear => PolicyClass::Linear,
                },
                seed: body.policy.seed.unwrap_or(1),
            };
            initial_policy(
                &init,
                d,
                u,
                &ds.spec.angle_states,
                &ds.spec.action_bounds,
                &x0,
            )
            .map_err(|e| core_invalid("policy", e))?
        }
    };
    let payload = OptimizePayload {
        model_id: m.id,
        start,
        warm_start_policy_id: body.warm_start_policy_id,
        cost,
        initial_mean: x0.mean.iter().copied().collect(),
        initial_cov: super::prediction::rows_of(&x0.cov),
        horizon: body.horizon,
        budget: BudgetLimits {
            max_line_searches: line_searches,
            max_evaluations: evaluations,
            max_restarts: restarts,
        },
    };
    let payload = serde_json::to_value(&payload).map_err(ApiError::internal)?;
    let job = super::jobs::enqueue(&app, JobKind::OptimizePolicy, &payload).await?;
    Ok((
        StatusCode::ACCEPTED,
        Json(OptimizeAccepted { job: job.into() }),
    ))
}

#[utoipa::path(get, path = "/v1/policies/{id}", tag = "policies",
    params(("id" = Uuid, Path, description = "Policy id")),
    responses((status = 200, body = PolicyDto), (status = 404, body = ErrorBody)))]
pub async fn get_policy(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<PolicyDto>> {
    let id = parse_id("policy", &id)?;
    Ok(Json(policy_dto(app.store.get_policy(id).await?)?))
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
pub struct ActRequest {
    /// The plant's state x (D).
    pub state: Vec<f64>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ActResponse {
    /// u = π(x) (U), within the action bounds.
    pub action: Vec<f64>,
}

#[utoipa::path(post, path = "/v1/policies/{id}/act", tag = "policies",
    params(("id" = Uuid, Path, description = "Policy id")),
    request_body = ActRequest,
    responses((status = 200, body = ActResponse), (status = 404, body = ErrorBody), (status = 422, body = ErrorBody)))]
pub async fn act(
    State(app): State<AppState>,
    Path(id): Path<String>,
    ApiJson(body): ApiJson<ActRequest>,
) -> ApiResult<Json<ActResponse>> {
    let id = parse_id("policy", &id)?;
    let slot = app.heavy.try_slot()?;
    let p = app.store.get_policy(id).await?;
    let doc = doc_of(&p)?;
    let x = validate::vector(
        "state",
        &body.state,
        doc.state_dim,
        "the policy (state_dim)",
    )?;
    let controller = doc
        .controller()
        .map_err(|e| ApiError::internal(anyhow::anyhow!("policy {id}: {e}")))?;
    let u = super::limits::compute(slot, move |_| controller.act(&x))
        .await?
        .map_err(|e| core_invalid("state", e))?;
    Ok(Json(ActResponse {
        action: u.iter().copied().collect(),
    }))
}

/// H steps from x_0 under a stored policy on `model` (with the policy's
/// cost per step, if it was optimised with one).
pub async fn predict_under_policy(
    app: &AppState,
    slot: super::limits::HeavySlot,
    model: Arc<DynamicsModel>,
    policy_id: Uuid,
    x0: Gaussian,
    horizon: usize,
) -> ApiResult<MultiStepPrediction> {
    let p = app.store.get_policy(policy_id).await?;
    let doc = doc_of(&p)?;
    let d = model.structure().state_dim;
    let u = model.structure().action_dim;
    if doc.state_dim != d || doc.action_dim != u {
        return Err(ApiError::invalid(
            "invalid_shape",
            format!(
                "policy_id: policy {policy_id} maps {} states to {} actions, the model has {d} and {u}",
                doc.state_dim, doc.action_dim
            ),
        ));
    }
    let cost = summary_of(&p)?.map(|s| s.cost);
    let traj = super::limits::compute(slot, move |cancel| {
        let controller = doc.controller()?;
        let cost = cost.map(|c| build_cost(&c, d)).transpose()?;
        Propagator::new(
            model.as_ref(),
            &controller,
            cost.as_ref()
                .map(|c| c.as_ref() as &dyn crate::core::moments::GaussianBlock),
        )?
        .trajectory_until(&x0, horizon, cancel)
    })
    .await?
    .map_err(|e| core_invalid("initial", e))?;
    Ok(MultiStepPrediction {
        steps: traj
            .states
            .iter()
            .skip(1)
            .map(GaussianDto::from_core)
            .collect(),
        actions: Some(traj.actions.iter().map(GaussianDto::from_core).collect()),
        cost: if traj.cost_mean.is_empty() {
            None
        } else {
            Some(traj.cost_mean.clone())
        },
        cost_std: if traj.cost_var.is_empty() {
            None
        } else {
            Some(traj.cost_var.iter().map(|v| v.max(0.0).sqrt()).collect())
        },
    })
}

/// Filters and paging of `GET /v1/policies`.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct PolicyQuery {
    /// Only policies optimised on this model.
    #[param(value_type = Option<Uuid>)]
    pub model_id: Option<String>,
    /// Only policies of this type.
    #[serde(rename = "type")]
    #[param(rename = "type")]
    pub kind: Option<PolicyKindDto>,
    /// At most this many items (1 to 1000, default 100).
    pub limit: Option<i64>,
    /// `next_cursor` of the previous page.
    #[param(schema_with = super::list::cursor_schema)]
    pub cursor: Option<String>,
}

#[utoipa::path(get, path = "/v1/policies", tag = "policies", params(PolicyQuery),
    responses((status = 200, description = "Policies, newest first", body = super::list::List<PolicyDto>)))]
pub async fn list_policies(
    State(app): State<AppState>,
    super::extract::ApiQuery(q): super::extract::ApiQuery<PolicyQuery>,
) -> ApiResult<Json<super::list::List<PolicyDto>>> {
    let page = super::list::page_request(q.limit, q.cursor.as_deref())?;
    let model = super::list::id_filter("model_id", q.model_id.as_deref())?;
    let kind = q.kind.map(|k| PolicyKind::from(k).as_str());
    let ps = app.store.list_policies(model, kind, &page).await?;
    Ok(Json(super::list::List::of(ps, policy_dto)?))
}

#[utoipa::path(delete, path = "/v1/policies/{id}", tag = "policies",
    params(("id" = Uuid, Path, description = "Policy id")),
    responses(
        (status = 204, description = "Deleted with the finished job that optimised it"),
        (status = 404, body = ErrorBody),
        (status = 409, description = "An unfinished job warm-starts from it", body = ErrorBody),
    ))]
pub async fn delete_policy(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    let id = parse_id("policy", &id)?;
    app.store.delete_policy(id).await?;
    Ok(StatusCode::NO_CONTENT)
}

crate::objects_only!(
    PolicySpecDto,
    CostDto,
    BudgetDto,
    OptimizePolicyRequest,
    ActRequest
);

#[cfg(test)]
mod tests {
    use super::*;

    // A cost's angle indices must name angle states of the dataset.
    #[test]
    fn cost_angles_must_be_angle_states() {
        let angles = [1usize];
        let pendulum = |a| CostDto::Pendulum {
            angle: Some(a),
            upright: None,
        };
        assert!(validate_cost(&pendulum(1), 2, &angles).is_ok());
        assert!(validate_cost(&pendulum(0), 2, &angles).is_err());
        assert!(validate_cost(&pendulum(2), 2, &angles).is_err());
        let saturating = |a: Vec<usize>| CostDto::Saturating {
            target: vec![0.0, 0.0],
            width: 1.0,
            angles: Some(a),
            weights: None,
        };
        assert!(validate_cost(&saturating(vec![1]), 2, &angles).is_ok());
        assert!(validate_cost(&saturating(vec![0]), 2, &angles).is_err());
        assert!(validate_cost(&saturating(vec![1, 1]), 2, &angles).is_err());
        let tip = |angle, base| CostDto::PoleTip {
            target: vec![0.0, 0.0],
            width: 1.0,
            angle,
            base,
            length: 1.0,
        };
        assert!(validate_cost(&tip(1, Some(0)), 2, &angles).is_ok());
        assert!(validate_cost(&tip(0, None), 2, &angles).is_err());
        assert!(validate_cost(&tip(1, Some(1)), 2, &angles).is_err());
    }
}
