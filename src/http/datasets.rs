//! Datasets and their rollouts.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use uuid::Uuid;

use super::AppState;
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::{ApiJson, ApiQuery, parse_id};
use super::flat::{FlatRows, TransitionRows};
use super::list::{List, PageQuery};
use super::relations::{RelationDto, validate_list};
use super::validate;
use crate::core::relations::{Method, ModelSpec, PositionVelocityPair};
use crate::store::datasets::{ActionBound, Dataset, DatasetSpec, NewDataset};
use crate::store::rollouts::{RolloutData, RolloutMeta};

/// One action's bounds: `u_max` (a number: [−u_max, u_max]) or `[lo, hi]`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize, ToSchema)]
#[serde(untagged)]
pub enum ActionBoundDto {
    /// u_max > 0: [−u_max, u_max].
    #[schema(example = 2.0)]
    Symmetric(f64),
    /// [lo, hi], lo < hi (e.g. a thrust in [0, 10]).
    #[schema(example = json!([0.0, 10.0]))]
    Range([f64; 2]),
}

impl ActionBoundDto {
    fn validate(&self, field: &str) -> ApiResult<ActionBound> {
        match *self {
            Self::Symmetric(m) => Ok(ActionBound::Symmetric(validate::positive(field, m)?)),
            Self::Range([lo, hi]) => {
                validate::number(&format!("{field}[0]"), lo)?;
                validate::number(&format!("{field}[1]"), hi)?;
                if lo >= hi {
                    return Err(ApiError::invalid(
                        "invalid_value",
                        format!("{field}: [lo, hi] needs lo < hi, got [{lo}, {hi}]"),
                    ));
                }
                Ok(ActionBound::Range([lo, hi]))
            }
        }
    }

    /// The stored bounds as shown.
    pub fn shown(b: Vec<ActionBound>) -> Vec<Self> {
        b.into_iter()
            .map(|b| match b {
                ActionBound::Symmetric(m) => Self::Symmetric(m),
                ActionBound::Range(r) => Self::Range(r),
            })
            .collect()
    }
}

/// Checks that every action (rows of U) lies within the dataset's bounds;
/// `field(t, j)` names an entry in messages.
fn check_action_bounds(
    bounds: &Option<Vec<ActionBound>>,
    actions: &crate::store::Matrix,
    field: &dyn Fn(usize, usize) -> String,
) -> ApiResult<()> {
    let Some(bounds) = bounds else {
        return Ok(());
    };
    for t in 0..actions.rows {
        for (j, b) in bounds.iter().enumerate() {
            let v = actions.data[t * actions.cols + j];
            let (lo, hi) = b.range();
            if !(lo..=hi).contains(&v) {
                return Err(ApiError::invalid(
                    "out_of_range",
                    format!(
                        "{}: {v} is outside the dataset's action_bounds[{j}] = [{lo}, {hi}]",
                        field(t, j)
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// A new dataset: the description of one system.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
pub struct CreateDataset {
    /// 1 to 256 characters, not all whitespace (kept trimmed), no NUL.
    #[schema(example = "pendulum")]
    pub name: String,
    /// D, the number of states (at most `--max-dim`, default 64).
    #[schema(example = 2)]
    pub state_dim: usize,
    /// U, the number of actions (at most `--max-dim`).
    #[schema(example = 1)]
    pub action_dim: usize,
    /// Sampling interval Δt in seconds (> 0).
    #[schema(example = 0.1)]
    pub dt: f64,
    /// One name per state.
    #[schema(example = json!(["dtheta", "theta"]))]
    pub state_names: Option<Vec<String>>,
    /// Indices of states that are angles (models see sin and cos of them).
    #[schema(example = json!([1]))]
    pub angle_states: Option<Vec<usize>>,
    /// Per action, its bounds: a number u_max for [−u_max, u_max], or
    /// `[lo, hi]` (lo < hi). Uploaded actions must lie within them (422
    /// otherwise), and policies saturate to them (sine saturation).
    #[schema(example = json!([3.0]))]
    pub action_bounds: Option<Vec<ActionBoundDto>>,
    /// Known (position index, velocity index) pairs, v = dp/dt.
    #[schema(example = json!([[1, 0]]))]
    pub position_velocity_pairs: Option<Vec<[usize; 2]>>,
    /// The default relation of each pair (one per pair, or one for all),
    /// used by models that give none: `"trapezoid"` (eq. 8; the default),
    /// `"semi_implicit_euler"`, `"euler"`, `"learned"` or an explicit
    /// `{"linear": …}` row (as `POST /v1/models` takes them).
    #[schema(example = json!(["semi_implicit_euler"]))]
    pub relations: Option<Vec<RelationDto>>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct DatasetDto {
    pub id: Uuid,
    pub name: String,
    pub state_dim: usize,
    pub action_dim: usize,
    pub dt: f64,
    pub state_names: Vec<String>,
    pub angle_states: Vec<usize>,
    pub action_bounds: Option<Vec<ActionBoundDto>>,
    pub position_velocity_pairs: Vec<[usize; 2]>,
    /// The default relation of each pair (empty: `trapezoid` for all).
    pub relations: Vec<RelationDto>,
    pub n_rollouts: usize,
    pub n_transitions: usize,
    pub created_at: DateTime<Utc>,
}

impl From<Dataset> for DatasetDto {
    fn from(d: Dataset) -> Self {
        Self {
            id: d.id,
            name: d.name,
            state_dim: d.state_dim,
            action_dim: d.action_dim,
            dt: d.dt,
            state_names: d.spec.state_names,
            angle_states: d.spec.angle_states,
            action_bounds: d.spec.action_bounds.map(ActionBoundDto::shown),
            position_velocity_pairs: d
                .spec
                .position_velocity_pairs
                .into_iter()
                .map(|(p, v)| [p, v])
                .collect(),
            relations: d
                .spec
                .relations
                .iter()
                .map(RelationDto::from_core)
                .collect(),
            n_rollouts: d.n_rollouts,
            n_transitions: d.n_transitions,
            created_at: d.created_at,
        }
    }
}

impl CreateDataset {
    /// Checks every field into a [`NewDataset`].
    pub fn validate(self, max_dim: usize) -> ApiResult<NewDataset> {
        let name = validate::name("name", &self.name)?;
        let d = self.state_dim;
        let u = self.action_dim;
        validate::at_least_one("state_dim", d)?;
        validate::limit("state_dim", d, max_dim)?;
        validate::limit("action_dim", u, max_dim)?;
        validate::positive("dt", self.dt)?;
        let state_names = match self.state_names {
            Some(names) => {
                if names.len() != d {
                    return Err(ApiError::invalid(
                        "invalid_shape",
                        format!("state_names: has {} names, state_dim is {d}", names.len()),
                    ));
                }
                names
                    .iter()
                    .enumerate()
                    .map(|(i, n)| validate::name(&format!("state_names[{i}]"), n))
                    .collect::<ApiResult<_>>()?
            }
            None => (0..d).map(|i| format!("x{i}")).collect(),
        };
        let angle_states = self.angle_states.unwrap_or_default();
        for (i, &a) in angle_states.iter().enumerate() {
            if a >= d {
                return Err(ApiError::invalid(
                    "invalid_value",
                    format!("angle_states[{i}]: state {a} does not exist (state_dim is {d})"),
                ));
            }
            if angle_states[..i].contains(&a) {
                return Err(ApiError::invalid(
                    "invalid_value",
                    format!("angle_states[{i}]: state {a} listed twice"),
                ));
            }
        }
        let action_bounds = match &self.action_bounds {
            None => None,
            Some(b) => {
                if b.len() != u {
                    return Err(ApiError::invalid(
                        "invalid_shape",
                        format!("action_bounds: has {} values, action_dim is {u}", b.len()),
                    ));
                }
                Some(
                    b.iter()
                        .enumerate()
                        .map(|(i, v)| v.validate(&format!("action_bounds[{i}]")))
                        .collect::<ApiResult<Vec<_>>>()?,
                )
            }
        };
        let pairs = self.position_velocity_pairs.unwrap_or_default();
        let mut used = Vec::new();
        for (i, &[p, v]) in pairs.iter().enumerate() {
            for (what, s) in [("position", p), ("velocity", v)] {
                if s >= d {
                    return Err(ApiError::invalid(
                        "invalid_value",
                        format!(
                            "position_velocity_pairs[{i}]: {what} state {s} does not exist (state_dim is {d})"
                        ),
                    ));
                }
                if used.contains(&s) {
                    return Err(ApiError::invalid(
                        "invalid_value",
                        format!(
                            "position_velocity_pairs[{i}]: state {s} is already in another pair"
                        ),
                    ));
                }
                used.push(s);
            }
            if p == v {
                return Err(ApiError::invalid(
                    "invalid_value",
                    format!(
                        "position_velocity_pairs[{i}]: position and velocity are the same state {p}"
                    ),
                ));
            }
        }
        let pairs: Vec<(usize, usize)> = pairs.into_iter().map(|[p, v]| (p, v)).collect();
        let relations = match &self.relations {
            None => Vec::new(),
            Some(_) if pairs.is_empty() => {
                return Err(ApiError::invalid(
                    "invalid_spec",
                    "relations: the dataset has no position_velocity_pairs to relate",
                ));
            }
            Some(list) => {
                let mut rel = validate_list("relations", list, pairs.len(), d, u)?;
                if rel.len() == 1 {
                    rel = vec![rel[0].clone(); pairs.len()];
                }
                // What the core checks beyond the shapes (terms on an
                // angle or on the velocity, …), for integral
                // reconstruction; a model checks them again for its method.
                let mut spec = ModelSpec::with_pairs(
                    Method::Integral,
                    d,
                    u,
                    self.dt,
                    angle_states.clone(),
                    pairs
                        .iter()
                        .map(|&(position, velocity)| PositionVelocityPair { position, velocity })
                        .collect(),
                );
                spec.validate()
                    .map_err(|e| super::error::core_invalid("position_velocity_pairs", e))?;
                spec.relations = rel.clone();
                spec.validate()
                    .map_err(|e| super::error::core_invalid("relations", e))?;
                rel
            }
        };
        Ok(NewDataset {
            name,
            state_dim: d,
            action_dim: u,
            dt: self.dt,
            spec: DatasetSpec {
                state_names,
                angle_states,
                action_bounds,
                position_velocity_pairs: pairs,
                relations,
            },
        })
    }
}

#[utoipa::path(post, path = "/v1/datasets", tag = "datasets",
    request_body = CreateDataset,
    responses(
        (status = 201, description = "Created", body = DatasetDto),
        (status = 400, description = "Malformed JSON", body = ErrorBody),
        (status = 422, description = "Invalid field", body = ErrorBody),
    ))]
pub async fn create_dataset(
    State(app): State<AppState>,
    ApiJson(body): ApiJson<CreateDataset>,
) -> ApiResult<(StatusCode, Json<DatasetDto>)> {
    let new = body.validate(app.config.max_dim)?;
    let d = app.store.insert_dataset(&new).await?;
    Ok((StatusCode::CREATED, Json(d.into())))
}

#[utoipa::path(get, path = "/v1/datasets", tag = "datasets", params(PageQuery),
    responses((status = 200, description = "Datasets, newest first", body = List<DatasetDto>)))]
pub async fn list_datasets(
    State(app): State<AppState>,
    ApiQuery(q): ApiQuery<PageQuery>,
) -> ApiResult<Json<List<DatasetDto>>> {
    let page = app.store.list_datasets(&q.request()?).await?;
    Ok(Json(List::of(page, |d| Ok(d.into()))?))
}

#[utoipa::path(get, path = "/v1/datasets/{id}", tag = "datasets",
    params(("id" = Uuid, Path, description = "Dataset id")),
    responses((status = 200, body = DatasetDto), (status = 404, body = ErrorBody)))]
pub async fn get_dataset(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<DatasetDto>> {
    let id = parse_id("dataset", &id)?;
    Ok(Json(app.store.get_dataset(id).await?.into()))
}

/// One transition (x_t, u_t, x_{t+1}).
#[derive(Debug, Deserialize, Serialize, ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
pub struct TransitionDto {
    pub state: Vec<f64>,
    pub action: Vec<f64>,
    pub next_state: Vec<f64>,
}

/// Either one trajectory (`states`: T + 1 rows of D, `actions`: T rows of U)
/// or a batch of independent `transitions`. Parsed straight into flat
/// buffers ([`super::flat`]), so an upload's parsed form is smaller than
/// its JSON text.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
pub struct CreateRollout {
    #[schema(value_type = Option<Vec<Vec<f64>>>, example = json!([[0.0, 0.0], [0.1, 0.01], [0.15, 0.03]]))]
    pub states: Option<FlatRows>,
    #[schema(value_type = Option<Vec<Vec<f64>>>, example = json!([[1.0], [0.5]]))]
    pub actions: Option<FlatRows>,
    #[schema(value_type = Option<Vec<TransitionDto>>)]
    pub transitions: Option<TransitionRows>,
}

impl CreateRollout {
    /// "Either `states` and `actions`, or `transitions`, not both" as JSON
    /// Schema: the document's `CreateRollout` is the derived fields `allOf`
    /// this `oneOf` ([`super::openapi`]); a field given as `null` is absent,
    /// as for serde.
    pub fn shape_schema() -> utoipa::openapi::schema::Schema {
        use utoipa::openapi::schema::{ObjectBuilder, OneOfBuilder, Type};
        let is = |t: Type| ObjectBuilder::new().schema_type(t);
        OneOfBuilder::new()
            .item(
                ObjectBuilder::new()
                    .description(Some("One trajectory"))
                    .property("states", is(Type::Array))
                    .property("actions", is(Type::Array))
                    .property("transitions", is(Type::Null))
                    .required("states")
                    .required("actions"),
            )
            .item(
                ObjectBuilder::new()
                    .description(Some("A batch of transitions"))
                    .property("transitions", is(Type::Array))
                    .property("states", is(Type::Null))
                    .property("actions", is(Type::Null))
                    .required("transitions"),
            )
            .build()
            .into()
    }

    /// Checks shapes, numbers and limits against the dataset.
    pub fn validate(self, ds: &Dataset, max_transitions: usize) -> ApiResult<RolloutData> {
        let (d, u) = (ds.state_dim, ds.action_dim);
        match (self.states, self.actions, self.transitions) {
            (Some(states), Some(actions), None) => {
                if states.rows < 2 {
                    return Err(ApiError::invalid(
                        "invalid_shape",
                        format!(
                            "states: has {} rows, a trajectory needs at least 2 (T + 1 with T ≥ 1)",
                            states.rows
                        ),
                    ));
                }
                validate::limit("actions (number of steps)", actions.rows, max_transitions)?;
                if actions.rows + 1 != states.rows {
                    return Err(ApiError::invalid(
                        "invalid_shape",
                        format!(
                            "actions: has {} rows but states has {}; a trajectory has T + 1 states and T actions",
                            actions.rows, states.rows
                        ),
                    ));
                }
                let states = validate::flat_rows(
                    states,
                    d,
                    &|i| format!("states[{i}]"),
                    "the dataset (state_dim)",
                )?;
                let actions = validate::flat_rows(
                    actions,
                    u,
                    &|i| format!("actions[{i}]"),
                    "the dataset (action_dim)",
                )?;
                check_action_bounds(&ds.spec.action_bounds, &actions, &|t, j| {
                    format!("actions[{t}][{j}]")
                })?;
                Ok(RolloutData::Trajectory { states, actions })
            }
            (None, None, Some(ts)) => {
                if ts.is_empty() {
                    return Err(ApiError::invalid(
                        "invalid_shape",
                        "transitions: must not be empty",
                    ));
                }
                validate::limit("transitions (number)", ts.len(), max_transitions)?;
                let field = |f: &'static str| move |i: usize| format!("transitions[{i}].{f}");
                let states =
                    validate::flat_rows(ts.states, d, &field("state"), "the dataset (state_dim)")?;
                let actions = validate::flat_rows(
                    ts.actions,
                    u,
                    &field("action"),
                    "the dataset (action_dim)",
                )?;
                let next_states = validate::flat_rows(
                    ts.next_states,
                    d,
                    &field("next_state"),
                    "the dataset (state_dim)",
                )?;
                check_action_bounds(&ds.spec.action_bounds, &actions, &|t, j| {
                    format!("transitions[{t}].action[{j}]")
                })?;
                Ok(RolloutData::Transitions {
                    states,
                    actions,
                    next_states,
                })
            }
            (None, None, None) => Err(ApiError::invalid(
                "invalid_shape",
                "body: give either states and actions (one trajectory) or transitions",
            )),
            (_, _, Some(_)) => Err(ApiError::invalid(
                "invalid_shape",
                "body: give either states and actions or transitions, not both",
            )),
            (Some(_), None, None) => Err(ApiError::invalid(
                "invalid_shape",
                "actions: missing (states given)",
            )),
            (None, Some(_), None) => Err(ApiError::invalid(
                "invalid_shape",
                "states: missing (actions given)",
            )),
        }
    }
}

#[derive(Debug, Serialize, ToSchema)]
pub struct RolloutDto {
    pub id: Uuid,
    pub dataset_id: Uuid,
    /// `trajectory` or `transitions`.
    pub kind: String,
    pub n_transitions: usize,
    /// What produced it, e.g. `experiment <id> iteration 3`, if not uploaded.
    pub source: Option<String>,
    pub created_at: DateTime<Utc>,
}

impl From<RolloutMeta> for RolloutDto {
    fn from(r: RolloutMeta) -> Self {
        Self {
            id: r.id,
            dataset_id: r.dataset_id,
            kind: r.kind,
            n_transitions: r.n_transitions,
            source: r.source,
            created_at: r.created_at,
        }
    }
}

/// A rollout with its numbers.
#[derive(Debug, Serialize, ToSchema)]
pub struct RolloutDataDto {
    #[serde(flatten)]
    pub meta: RolloutDto,
    pub states: Vec<Vec<f64>>,
    pub actions: Vec<Vec<f64>>,
    /// Only for `transitions`.
    pub next_states: Option<Vec<Vec<f64>>>,
}

#[utoipa::path(post, path = "/v1/datasets/{id}/rollouts", tag = "datasets",
    params(("id" = Uuid, Path, description = "Dataset id")),
    request_body = CreateRollout,
    responses(
        (status = 201, description = "Stored whole", body = RolloutDto),
        (status = 404, body = ErrorBody), (status = 413, body = ErrorBody), (status = 422, body = ErrorBody),
    ))]
pub async fn create_rollout(
    State(app): State<AppState>,
    Path(id): Path<String>,
    ApiJson(body): ApiJson<CreateRollout>,
) -> ApiResult<(StatusCode, Json<RolloutDto>)> {
    let id = parse_id("dataset", &id)?;
    let ds = app.store.get_dataset(id).await?;
    let data = body.validate(&ds, app.config.max_upload_transitions)?;
    let meta = app.store.insert_rollout(id, data).await?;
    metrics::counter!("pilcod_transitions_uploaded_total").increment(meta.n_transitions as u64);
    Ok((StatusCode::CREATED, Json(meta.into())))
}

#[utoipa::path(get, path = "/v1/datasets/{id}/rollouts", tag = "datasets",
    params(("id" = Uuid, Path, description = "Dataset id"), PageQuery),
    responses((status = 200, description = "The dataset's rollouts, newest first", body = List<RolloutDto>),
        (status = 404, body = ErrorBody)))]
pub async fn list_rollouts(
    State(app): State<AppState>,
    Path(id): Path<String>,
    ApiQuery(q): ApiQuery<PageQuery>,
) -> ApiResult<Json<List<RolloutDto>>> {
    let id = parse_id("dataset", &id)?;
    let page = q.request()?;
    app.store.get_dataset(id).await?;
    let rs = app.store.list_rollouts_page(id, &page).await?;
    Ok(Json(List::of(rs, |r| Ok(r.into()))?))
}

#[utoipa::path(get, path = "/v1/datasets/{id}/rollouts/{rollout_id}", tag = "datasets",
    params(("id" = Uuid, Path, description = "Dataset id"), ("rollout_id" = Uuid, Path, description = "Rollout id")),
    responses((status = 200, body = RolloutDataDto), (status = 404, body = ErrorBody)))]
pub async fn get_rollout(
    State(app): State<AppState>,
    Path((id, rollout_id)): Path<(String, String)>,
) -> ApiResult<Json<RolloutDataDto>> {
    let id = parse_id("dataset", &id)?;
    let rid = parse_id("rollout", &rollout_id)?;
    let r = app.store.get_rollout(id, rid).await?;
    let (states, actions, next_states) = match r.data {
        RolloutData::Trajectory { states, actions } => (states.to_rows(), actions.to_rows(), None),
        RolloutData::Transitions {
            states,
            actions,
            next_states,
        } => (
            states.to_rows(),
            actions.to_rows(),
            Some(next_states.to_rows()),
        ),
    };
    Ok(Json(RolloutDataDto {
        meta: r.meta.into(),
        states,
        actions,
        next_states,
    }))
}

#[utoipa::path(delete, path = "/v1/datasets/{id}", tag = "datasets",
    params(("id" = Uuid, Path, description = "Dataset id")),
    responses(
        (status = 204, description = "Deleted, with its rollouts, models, their policies and finished jobs"),
        (status = 404, body = ErrorBody),
        (status = 409, description = "An unfinished job uses it (the message names the job), or an experiment owns it", body = ErrorBody),
    ))]
pub async fn delete_dataset(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    let id = parse_id("dataset", &id)?;
    app.store.delete_dataset(id).await?;
    Ok(StatusCode::NO_CONTENT)
}

#[utoipa::path(delete, path = "/v1/datasets/{id}/rollouts/{rollout_id}", tag = "datasets",
    params(("id" = Uuid, Path, description = "Dataset id"), ("rollout_id" = Uuid, Path, description = "Rollout id")),
    responses(
        (status = 204, description = "Deleted"),
        (status = 404, body = ErrorBody),
        (status = 409, description = "A model is trained on it (the message names the model)", body = ErrorBody),
    ))]
pub async fn delete_rollout(
    State(app): State<AppState>,
    Path((id, rollout_id)): Path<(String, String)>,
) -> ApiResult<StatusCode> {
    let id = parse_id("dataset", &id)?;
    let rid = parse_id("rollout", &rollout_id)?;
    app.store.delete_rollout(id, rid).await?;
    Ok(StatusCode::NO_CONTENT)
}

crate::objects_only!(CreateDataset, serialize: TransitionDto, CreateRollout);
