//! Liveness, readiness and Prometheus metrics.

use std::sync::OnceLock;
use std::sync::atomic::Ordering;
use std::time::Instant;

use axum::Json;
use axum::extract::{MatchedPath, Request, State};
use axum::http::header;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use metrics_exporter_prometheus::{PrometheusBuilder, PrometheusHandle};
use serde::Serialize;
use utoipa::ToSchema;

use super::AppState;
use super::error::{ApiError, ApiResult, ErrorBody};
use crate::jobs::JobKind;
use crate::store::jobs::JobStatus;

#[derive(Debug, Serialize, ToSchema)]
pub struct HealthDto {
    #[schema(example = "ok")]
    pub status: String,
}

#[utoipa::path(get, path = "/healthz", tag = "health", responses((status = 200, body = HealthDto)))]
pub async fn healthz() -> Json<HealthDto> {
    Json(HealthDto {
        status: "ok".into(),
    })
}

#[utoipa::path(get, path = "/readyz", tag = "health",
    responses((status = 200, body = HealthDto), (status = 503, body = ErrorBody)))]
pub async fn readyz(State(app): State<AppState>) -> ApiResult<Json<HealthDto>> {
    if app.shutting_down.load(Ordering::Relaxed) {
        return Err(ApiError::Unavailable("shutting down".into()));
    }
    if !app.store.ping().await {
        return Err(ApiError::Unavailable("database not reachable".into()));
    }
    let writable = tokio::time::timeout(READY_WRITE_TIMEOUT, app.store.writable()).await;
    if !matches!(writable, Ok(true)) {
        return Err(ApiError::Unavailable("database not writable".into()));
    }
    Ok(Json(HealthDto {
        status: "ready".into(),
    }))
}

/// How long readiness waits for the database's write lock.
const READY_WRITE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(5);

/// The process-wide Prometheus recorder (installed once; every server in
/// the process shares it, as tests run several).
pub fn metrics_handle() -> PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE
        .get_or_init(|| {
            let buckets = [
                0.001, 0.005, 0.01, 0.05, 0.1, 0.5, 1.0, 5.0, 10.0, 60.0, 300.0, 1800.0,
            ];
            let builder = PrometheusBuilder::new();
            let builder = builder
                .set_buckets(&buckets)
                .unwrap_or_else(|_| PrometheusBuilder::new());
            let recorder = builder.build_recorder();
            let handle = recorder.handle();
            // If another recorder is already installed, this handle still renders (empty).
            let _ = metrics::set_global_recorder(recorder);
            handle
        })
        .clone()
}

#[utoipa::path(get, path = "/metrics", tag = "health",
    responses((status = 200, description = "Prometheus text exposition", body = String, content_type = "text/plain")))]
pub async fn metrics_endpoint(State(app): State<AppState>) -> Response {
    if let Ok(counts) = app.store.job_counts().await {
        // Every (kind, status) is set, to 0 when no job has it, so a gauge
        // never keeps the count of jobs that have since moved on.
        let mut kinds: Vec<String> = JobKind::ALL.iter().map(|k| k.to_string()).collect();
        for (kind, _, _) in &counts {
            if !kinds.contains(kind) {
                kinds.push(kind.clone());
            }
        }
        let count = |kind: Option<&str>, status: JobStatus| -> i64 {
            counts
                .iter()
                .filter(|(k, s, _)| *s == status && kind.is_none_or(|kind| kind == k))
                .map(|(_, _, n)| n)
                .sum()
        };
        for status in JobStatus::ALL {
            metrics::gauge!("pilcod_jobs", "status" => status.as_str())
                .set(count(None, status) as f64);
            for kind in &kinds {
                metrics::gauge!("pilcod_jobs_by_kind", "kind" => kind.clone(), "status" => status.as_str())
                    .set(count(Some(kind), status) as f64);
            }
        }
    }
    app.metrics.run_upkeep();
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        app.metrics.render(),
    )
        .into_response()
}

/// Counts requests and times them by method, matched route and status.
pub async fn track_requests(req: Request, next: Next) -> Response {
    let start = Instant::now();
    let method = req.method().to_string();
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".to_string());
    let response = next.run(req).await;
    let status = response.status().as_u16().to_string();
    metrics::counter!("pilcod_http_requests_total", "method" => method.clone(), "route" => route.clone(), "status" => status.clone())
        .increment(1);
    metrics::histogram!("pilcod_http_request_duration_seconds", "method" => method, "route" => route, "status" => status)
        .record(start.elapsed().as_secs_f64());
    response
}
