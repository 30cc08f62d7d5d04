//! Jobs: status, progress, result; cancellation.

use axum::Json;
use axum::extract::{Path, State};
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use uuid::Uuid;

use super::AppState;
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::{ApiQuery, parse_id};
use super::list::{List, page_request};
use crate::jobs::JobKind;
use crate::store::jobs::{Job, JobStatus, Parent};
use crate::store::{StoreError, StoreResult, WriteTx};
use axum::http::{HeaderMap, StatusCode};
use axum::response::Response;

/// Creates a resource that a job of `kind` runs, in one write transaction:
/// `insert` writes its row (and what it needs) and gives its id, a job is
/// queued with `{key: id}` as its payload, `set_job` links the row to the
/// job, and `get` reads the row back. The answer shows the resource as
/// accepted (queued): it is read inside the transaction, before any worker
/// (woken after the commit, or polling) can claim the job. Models trained
/// by a job, experiments and studies are created through it; a job that
/// creates its row itself (a policy optimisation) through [`enqueue`].
pub(super) async fn create_with_job<R>(
    app: &AppState,
    kind: JobKind,
    key: &str,
    insert: impl AsyncFnOnce(&mut WriteTx) -> StoreResult<Uuid>,
    set_job: impl AsyncFnOnce(&mut WriteTx, Uuid, Uuid) -> StoreResult<()>,
    get: impl AsyncFnOnce(&mut WriteTx, Uuid) -> StoreResult<R>,
) -> ApiResult<(R, Job)> {
    let mut tx = app.store.begin_write().await?;
    let id = insert(&mut tx).await?;
    let job = enqueue_tx(app, &mut tx, kind, &serde_json::json!({ key: id })).await?;
    set_job(&mut tx, id, job.id).await?;
    let row = get(&mut tx, id).await?;
    tx.commit().await.map_err(StoreError::from)?;
    app.job_enqueued();
    Ok((row, job))
}

/// Queues a job of `kind` with `payload` on its own, and answers with it as
/// accepted (read before its commit, like [`create_with_job`]'s).
pub(super) async fn enqueue(
    app: &AppState,
    kind: JobKind,
    payload: &serde_json::Value,
) -> ApiResult<Job> {
    let mut tx = app.store.begin_write().await?;
    let job = enqueue_tx(app, &mut tx, kind, payload).await?;
    tx.commit().await.map_err(StoreError::from)?;
    app.job_enqueued();
    Ok(job)
}

/// Queues the job in `tx` and reads it back there (no worker can have
/// claimed it before the commit).
async fn enqueue_tx(
    app: &AppState,
    tx: &mut WriteTx,
    kind: JobKind,
    payload: &serde_json::Value,
) -> StoreResult<Job> {
    let job_id =
        crate::store::jobs::enqueue_tx(tx, kind.as_str(), payload, app.config.max_attempts).await?;
    crate::store::jobs::get_tx(tx, job_id).await
}

/// What the job of `owner` (e.g. `experiment {id}`) stored, its `what`
/// (`report`, `summary`): a conflict naming the job's status until it has.
pub(super) fn job_product<T>(
    owner: &str,
    what: &str,
    product: Option<T>,
    status: Option<JobStatus>,
) -> ApiResult<T> {
    product.ok_or_else(|| {
        ApiError::Conflict(format!(
            "{owner} has no {what} yet (job {})",
            status.map_or("unknown", JobStatus::as_str)
        ))
    })
}

/// An SVG figure the job of `owner` stored, its `what` (`plot`, `figure
/// cost_to_go.svg`): a conflict until it has.
pub(super) fn job_svg(owner: &str, what: &str, svg: Option<String>) -> ApiResult<Response> {
    use axum::response::IntoResponse;
    match svg {
        Some(svg) => {
            Ok(([(axum::http::header::CONTENT_TYPE, "image/svg+xml")], svg).into_response())
        }
        None => Err(ApiError::Conflict(format!("{owner} has no {what} yet"))),
    }
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, ToSchema, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum JobStatusDto {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl From<JobStatus> for JobStatusDto {
    fn from(s: JobStatus) -> Self {
        match s {
            JobStatus::Queued => JobStatusDto::Queued,
            JobStatus::Running => JobStatusDto::Running,
            JobStatus::Succeeded => JobStatusDto::Succeeded,
            JobStatus::Failed => JobStatusDto::Failed,
            JobStatus::Cancelled => JobStatusDto::Cancelled,
        }
    }
}

impl From<JobStatusDto> for JobStatus {
    fn from(s: JobStatusDto) -> Self {
        match s {
            JobStatusDto::Queued => JobStatus::Queued,
            JobStatusDto::Running => JobStatus::Running,
            JobStatusDto::Succeeded => JobStatus::Succeeded,
            JobStatusDto::Failed => JobStatus::Failed,
            JobStatusDto::Cancelled => JobStatus::Cancelled,
        }
    }
}

/// How far a running job has come.
#[derive(Debug, Serialize, ToSchema)]
pub struct ProgressDto {
    /// e.g. `training`, `optimising`, `iteration`.
    pub stage: String,
    pub step: u64,
    pub of: Option<u64>,
    /// Latest objective value.
    pub value: Option<f64>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct JobDto {
    pub id: Uuid,
    /// `train_model`, `optimize_policy`, `experiment`, `study` or
    /// `study_run` (one run of a study, a part of the study's job).
    pub kind: String,
    pub status: JobStatusDto,
    pub progress: Option<ProgressDto>,
    pub attempts: u32,
    pub max_attempts: u32,
    pub cancel_requested: bool,
    pub error: Option<String>,
    /// While the job runs, the worker holding its lease:
    /// `host/pid.pool/wN` (the machine, the `pilcod serve` or
    /// `pilcod worker` process, the worker slot); `null` otherwise.
    pub lease_owner: Option<String>,
    /// The worker that claimed the latest attempt (same form), kept after
    /// the job ends; `null` before any worker claimed it.
    pub worker: Option<String>,
    /// The job this one is a part of (a `study_run`'s study job); `null`
    /// for a job of its own. `GET /v1/jobs?parent_id=…` lists the parts.
    pub parent_id: Option<Uuid>,
    /// What the job produced (ids of the model, policy, experiment; summary numbers).
    #[schema(value_type = Option<Object>)]
    pub result: Option<serde_json::Value>,
    pub created_at: DateTime<Utc>,
    pub started_at: Option<DateTime<Utc>>,
    pub finished_at: Option<DateTime<Utc>>,
    pub updated_at: DateTime<Utc>,
}

impl From<Job> for JobDto {
    fn from(j: Job) -> Self {
        Self {
            id: j.id,
            kind: j.kind,
            status: j.status.into(),
            progress: j.progress.map(|p| ProgressDto {
                stage: p.stage,
                step: p.step,
                of: p.of,
                value: p.value,
            }),
            attempts: j.attempts,
            max_attempts: j.max_attempts,
            cancel_requested: j.cancel_requested,
            error: j.error,
            lease_owner: j.lease_owner,
            worker: j.worker,
            parent_id: j.parent_id,
            result: j.result,
            created_at: j.created_at,
            started_at: j.started_at,
            finished_at: j.finished_at,
            updated_at: j.updated_at,
        }
    }
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct JobQuery {
    /// Only jobs with this status.
    pub status: Option<JobStatusDto>,
    /// Only jobs of this kind.
    pub kind: Option<String>,
    /// Only the parts of this job (a study's job: its `study_run` jobs).
    #[param(value_type = Option<String>, format = Uuid)]
    pub parent_id: Option<String>,
    /// `true`: only jobs that are no other job's part (a study's job, not
    /// its `study_run` jobs; what the dashboard lists). Filters combine, so
    /// with `parent_id` the list is empty.
    pub top_level: Option<bool>,
    /// At most this many items (1 to 1000, default 100).
    pub limit: Option<i64>,
    /// `next_cursor` of the previous page.
    #[param(schema_with = super::list::cursor_schema)]
    pub cursor: Option<String>,
    /// Only jobs whose `updated_at` is at or after this instant (RFC 3339,
    /// e.g. `2026-01-01T12:00:00.000Z`): poll with the largest `updated_at`
    /// seen so far to get what changed since (that job comes again).
    #[param(value_type = Option<String>, format = DateTime)]
    pub updated_since: Option<String>,
}

/// Parses `updated_since` into the store's timestamp form.
fn updated_since(raw: Option<&str>) -> ApiResult<Option<String>> {
    raw.map(|r| {
        DateTime::parse_from_rfc3339(r)
            .map(|t| {
                t.with_timezone(&Utc)
                    .to_rfc3339_opts(chrono::SecondsFormat::Millis, true)
            })
            .map_err(|e| {
                ApiError::bad_request(
                    "invalid_query",
                    format!("updated_since: {r:?} is not an RFC 3339 time ({e})"),
                )
            })
    })
    .transpose()
}

#[utoipa::path(get, path = "/v1/jobs", tag = "jobs", params(JobQuery),
    responses((status = 200, description = "Jobs, newest first", body = List<JobDto>), (status = 400, body = ErrorBody)))]
pub async fn list_jobs(
    State(app): State<AppState>,
    ApiQuery(q): ApiQuery<JobQuery>,
) -> ApiResult<Json<List<JobDto>>> {
    let page = page_request(q.limit, q.cursor.as_deref())?;
    let since = updated_since(q.updated_since.as_deref())?;
    let parent = q
        .parent_id
        .as_deref()
        .map(|p| {
            super::extract::canonical_uuid(p).ok_or_else(|| {
                ApiError::bad_request(
                    "invalid_query",
                    format!("parent_id: {p:?} is not a job id (a hyphenated UUID)"),
                )
            })
        })
        .transpose()?;
    let parent = match (parent, q.top_level) {
        // Filters combine: a job's parts are never top-level jobs.
        (Some(_), Some(true)) => {
            return Ok(Json(List {
                items: Vec::new(),
                next_cursor: None,
            }));
        }
        (Some(p), _) => Parent::Of(p),
        (None, Some(true)) => Parent::None,
        (None, _) => Parent::Any,
    };
    let jobs = app
        .store
        .list_jobs(
            q.status.map(Into::into),
            q.kind.as_deref(),
            parent,
            since.as_deref(),
            &page,
        )
        .await?;
    Ok(Json(List::of(jobs, |j| Ok(j.into()))?))
}

#[utoipa::path(get, path = "/v1/jobs/{id}", tag = "jobs",
    params(("id" = Uuid, Path, description = "Job id")),
    responses(
        (status = 200, body = JobDto,
         headers(("ETag" = String, description = "Changes whenever the job does"))),
        (status = 304, description = "`If-None-Match` names the current `ETag`: unchanged (no body)"),
        (status = 404, body = ErrorBody)))]
pub async fn get_job(
    State(app): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    let id = parse_id("job", &id)?;
    let job: JobDto = app.store.get_job(id).await?.into();
    super::etag::json_with_etag(&headers, &job)
}

#[utoipa::path(post, path = "/v1/jobs/{id}/cancel", tag = "jobs",
    params(("id" = Uuid, Path, description = "Job id")),
    responses(
        (status = 200, description = "Cancelled (queued) or cancellation requested (running)", body = JobDto),
        (status = 404, body = ErrorBody),
        (status = 409, description = "Already finished", body = ErrorBody),
    ))]
pub async fn cancel_job(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<JobDto>> {
    let id = parse_id("job", &id)?;
    let job = app.store.cancel_job(id).await.map_err(ApiError::from)?;
    Ok(Json(job.into()))
}

#[utoipa::path(delete, path = "/v1/jobs/{id}", tag = "jobs",
    params(("id" = Uuid, Path, description = "Job id")),
    responses(
        (status = 204, description = "Deleted (a policy it optimised forgets it)"),
        (status = 404, body = ErrorBody),
        (status = 409, description = "Unfinished, or the job of a model, experiment or study (delete that instead)", body = ErrorBody),
    ))]
pub async fn delete_job(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    let id = parse_id("job", &id)?;
    app.store.delete_job(id).await?;
    Ok(StatusCode::NO_CONTENT)
}
