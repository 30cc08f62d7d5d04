//! Live job progress as Server-Sent Events (`GET /v1/jobs/{id}/events`)
//! and the cheap poll's validator (the `ETag` of `GET /v1/jobs/{id}`).
//!
//! The stream reads the job's row at the job's progress rate
//! (`--progress-interval-ms`, at least 50 ms) and sends what changed:
//!
//! - `status`: the whole job (as `GET /v1/jobs/{id}`) first, and whenever
//!   its status or its cancellation flag changes;
//! - `progress`: the job's `progress` object whenever it changed;
//! - `end`: the whole job once it is `succeeded` (with its `result`),
//!   `failed` or `cancelled` (with its `error`); then the stream closes;
//! - `deleted`: the job was deleted while watched; then the stream closes.
//!
//! A comment line (`: heartbeat`) goes out after 15 s without an event, so
//! proxies keep the connection. Events carry increasing `id`s, and the
//! first one a `retry` of 3 s; the stream is state, not a log, so a client
//! that reconnects (EventSource does, unless closed) gets the job's current
//! `status` again rather than a replay. The stream also closes when the
//! server begins to shut down. Browsers' `EventSource` cannot send an
//! `Authorization` header: with tokens configured they authenticate with
//! the dashboard's cookie (see [`super::auth`]).

use std::collections::VecDeque;
use std::convert::Infallible;
use std::sync::atomic::Ordering;
use std::time::Duration;

use axum::extract::{Path, State};
use axum::http::{HeaderValue, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use futures_util::stream::Stream;
use uuid::Uuid;

use super::AppState;
use super::error::{ApiResult, ErrorBody};
use super::extract::parse_id;
use super::jobs::JobDto;
use super::limits::HeavySlot;
use crate::store::StoreError;
use crate::store::jobs::{Job, JobStatus, Progress};

/// Idle time after which a heartbeat comment is sent.
pub const HEARTBEAT: Duration = Duration::from_secs(15);
/// The `retry` the first event advises (EventSource's reconnection delay).
pub const RETRY: Duration = Duration::from_secs(3);
/// The fastest the stream reads the job, whatever the progress rate.
const MIN_POLL: Duration = Duration::from_millis(50);

/// One event of the stream as the document describes it (OpenAPI 3.1: the
/// `text/event-stream` schema is one event's fields): `event`, `id`,
/// `retry` (the first event only) and `data`, a JSON text whose schema
/// depends on the event (`contentMediaType` + `contentSchema`): the job for
/// `status` and `end`, its progress for `progress`, the job's id for
/// `deleted`.
pub struct JobEvent;

impl utoipa::PartialSchema for JobEvent {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{ObjectBuilder, OneOfBuilder, Type};
        use utoipa::openapi::{Ref, RefOr, Schema};
        let string = || ObjectBuilder::new().schema_type(Type::String);
        let event = |names: &[&str], data: RefOr<Schema>, description: &str| {
            ObjectBuilder::new()
                .schema_type(Type::Object)
                .description(Some(description))
                .property("event", string().enum_values(Some(names.iter().copied())))
                .required("event")
                .property("id", string().description(Some("Increasing from 0")))
                .required("id")
                .property(
                    "retry",
                    ObjectBuilder::new()
                        .schema_type(Type::Integer)
                        .minimum(Some(0))
                        .description(Some("Reconnection delay in ms (first event only)")),
                )
                .property(
                    "data",
                    string()
                        .content_media_type("application/json")
                        .content_schema(Some(data)),
                )
                .required("data")
        };
        let deleted = ObjectBuilder::new()
            .schema_type(Type::Object)
            .property(
                "id",
                string().format(Some(utoipa::openapi::SchemaFormat::KnownFormat(
                    utoipa::openapi::KnownFormat::Uuid,
                ))),
            )
            .required("id");
        OneOfBuilder::new()
            .item(event(
                &["status", "end"],
                Ref::from_schema_name("JobDto").into(),
                "The job: first, on a status or cancellation change, and at its end",
            ))
            .item(event(
                &["progress"],
                Ref::from_schema_name("ProgressDto").into(),
                "The job's progress, when it changed",
            ))
            .item(event(
                &["deleted"],
                deleted.into(),
                "The job was deleted while watched",
            ))
            .into()
    }
}

impl utoipa::ToSchema for JobEvent {
    fn schemas(
        schemas: &mut Vec<(
            String,
            utoipa::openapi::RefOr<utoipa::openapi::schema::Schema>,
        )>,
    ) {
        use utoipa::PartialSchema;
        schemas.push(("JobDto".into(), JobDto::schema()));
        <JobDto as utoipa::ToSchema>::schemas(schemas);
    }
}

#[utoipa::path(get, path = "/v1/jobs/{id}/events", tag = "jobs",
    params(("id" = Uuid, Path, description = "Job id")),
    responses(
        (status = 200, content_type = "text/event-stream", body = JobEvent,
         description = "Server-Sent Events until the job ends: `status` (data: the job, first \
            and on every status or cancellation change), `progress` (data: the job's `progress`, \
            on every change, at most once per progress interval), `end` (data: the finished job \
            with its `result` or `error`; then the stream closes), `deleted` (the job was \
            deleted; then the stream closes). A `: heartbeat` comment after 15 s without an event."),
        (status = 404, body = ErrorBody),
        (status = 503, body = ErrorBody, description = "`--max-event-streams` streams are \
            open; retry after `Retry-After` seconds"),
    ))]
pub async fn job_events(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    let id = parse_id("job", &id)?;
    let job = app.store.get_job(id).await?;
    let slot = app.event_streams.try_slot()?;
    let interval = app.config.progress_interval().max(MIN_POLL);
    let stream = Watch::new(app, id, interval, job, slot).into_stream();
    let mut response = Sse::new(stream)
        .keep_alive(KeepAlive::new().interval(HEARTBEAT).text("heartbeat"))
        .into_response();
    // No proxy may buffer or cache the stream.
    response.headers_mut().insert(
        header::CACHE_CONTROL,
        HeaderValue::from_static("no-cache, no-store"),
    );
    response
        .headers_mut()
        .insert("x-accel-buffering", HeaderValue::from_static("no"));
    Ok(response)
}

/// What the stream last sent about a job.
#[derive(Debug, Clone, PartialEq)]
struct Seen {
    status: JobStatus,
    cancel_requested: bool,
    progress: Option<Progress>,
}

impl Seen {
    fn of(job: &Job) -> Self {
        Self {
            status: job.status,
            cancel_requested: job.cancel_requested,
            progress: job.progress.clone(),
        }
    }
}

/// The state of one stream.
struct Watch {
    app: AppState,
    id: Uuid,
    interval: Duration,
    seen: Option<Seen>,
    pending: VecDeque<Event>,
    next_id: u64,
    done: bool,
    /// Held while the stream is open (`--max-event-streams`).
    _slot: HeavySlot,
}

impl Watch {
    fn new(app: AppState, id: Uuid, interval: Duration, first: Job, slot: HeavySlot) -> Self {
        let mut w = Self {
            app,
            id,
            interval,
            seen: None,
            pending: VecDeque::new(),
            next_id: 0,
            done: false,
            _slot: slot,
        };
        w.observe(first);
        w
    }

    fn push(&mut self, name: &str, data: &impl serde::Serialize) {
        let mut event = Event::default().event(name).id(self.next_id.to_string());
        if self.next_id == 0 {
            event = event.retry(RETRY);
        }
        self.next_id += 1;
        let data = serde_json::to_string(data).unwrap_or_else(|_| "null".into());
        self.pending.push_back(event.data(data));
    }

    /// Queues the events that tell what changed since the last look.
    fn observe(&mut self, job: Job) {
        let now = Seen::of(&job);
        let before = self.seen.replace(now.clone());
        let status_changed = before
            .as_ref()
            .is_none_or(|b| b.status != now.status || b.cancel_requested != now.cancel_requested);
        let progress_changed = before
            .as_ref()
            .map_or(now.progress.is_some(), |b| b.progress != now.progress);
        let dto = JobDto::from(job);
        if status_changed {
            self.push("status", &dto);
        }
        if progress_changed && let Some(p) = &dto.progress {
            self.push("progress", p);
        }
        if now.status.is_terminal() {
            self.push("end", &dto);
            self.done = true;
        }
    }

    /// The next event: a queued one, else the next change of the job.
    async fn next(&mut self) -> Option<Event> {
        loop {
            if let Some(e) = self.pending.pop_front() {
                return Some(e);
            }
            if self.done {
                return None;
            }
            tokio::time::sleep(self.interval).await;
            if self.app.shutting_down.load(Ordering::Relaxed) {
                return None;
            }
            match self.app.store.get_job(self.id).await {
                Ok(job) => self.observe(job),
                Err(StoreError::NotFound { .. }) => {
                    self.push("deleted", &serde_json::json!({ "id": self.id }));
                    self.done = true;
                }
                // A busy or closing database: look again next time.
                Err(e) => tracing::warn!(job = %self.id, error = %e, "job events: read failed"),
            }
        }
    }

    fn into_stream(self) -> impl Stream<Item = Result<Event, Infallible>> + Send + 'static {
        futures_util::stream::unfold(self, |mut w| async move {
            let e = w.next().await?;
            Some((Ok(e), w))
        })
    }
}
