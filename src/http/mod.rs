//! The HTTP edge: the axum router, handlers, DTOs (serde + utoipa) and the
//! one error type. A handler extracts, validates into a domain value, calls
//! the store, the core or the queue, and maps the result; the SQL lives in
//! [`crate::store`], the numerics in [`crate::core`].

pub mod datasets;
pub mod error;
pub mod experiments;
pub mod extract;
pub mod health;
pub mod jobs;
pub mod limits;
pub mod list;
pub mod models;
pub mod openapi;
pub mod options;
pub mod policies;
pub mod relations;
pub mod studies;
pub mod validate;

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::http::Request;
use axum::routing::{get, post};
use metrics_exporter_prometheus::PrometheusHandle;
use tokio::sync::Notify;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::TraceLayer;
use utoipa_swagger_ui::SwaggerUi;

use crate::config::Config;
use crate::store::Store;
use error::ApiError;

/// What every handler can reach.
#[derive(Debug, Clone)]
pub struct AppState {
    pub store: Store,
    pub config: Arc<Config>,
    /// Wakes idle workers when a job is enqueued.
    pub wake: Arc<Notify>,
    pub metrics: PrometheusHandle,
    /// Set when shutdown begins (readiness turns 503).
    pub shutting_down: Arc<AtomicBool>,
    /// Rebuilt models, shared with the workers.
    pub models: crate::jobs::models::ModelCache,
}

impl AppState {
    /// Tells the workers a job is waiting.
    pub fn job_enqueued(&self) {
        self.wake.notify_waiters();
    }
}

/// The whole API: routes, Swagger UI at `/docs`, and the layers (request
/// ids, tracing spans, metrics, timeout, body limit, panic → 500).
pub fn router(state: AppState) -> Router {
    let body_limit = state.config.max_body_bytes;
    let timeout = state.config.request_timeout();
    let v1 = Router::new()
        .route(
            "/datasets",
            post(datasets::create_dataset).get(datasets::list_datasets),
        )
        .route(
            "/datasets/{id}",
            get(datasets::get_dataset).delete(datasets::delete_dataset),
        )
        .route(
            "/datasets/{id}/rollouts",
            post(datasets::create_rollout).get(datasets::list_rollouts),
        )
        .route(
            "/datasets/{id}/rollouts/{rollout_id}",
            get(datasets::get_rollout).delete(datasets::delete_rollout),
        )
        .route(
            "/models",
            post(models::create_model).get(models::list_models),
        )
        .route(
            "/models/{id}",
            get(models::get_model).delete(models::delete_model),
        )
        .route("/models/{id}/predict", post(models::predict))
        .route("/policies/optimize", post(policies::optimize))
        .route("/policies", get(policies::list_policies))
        .route(
            "/policies/{id}",
            get(policies::get_policy).delete(policies::delete_policy),
        )
        .route("/policies/{id}/act", post(policies::act))
        .route(
            "/experiments",
            post(experiments::create_experiment).get(experiments::list_experiments),
        )
        .route(
            "/experiments/{id}",
            get(experiments::get_experiment).delete(experiments::delete_experiment),
        )
        .route("/experiments/{id}/report", get(experiments::get_report))
        .route("/experiments/{id}/plot.svg", get(experiments::get_plot))
        .route(
            "/studies",
            post(studies::create_study).get(studies::list_studies),
        )
        .route(
            "/studies/{id}",
            get(studies::get_study).delete(studies::delete_study),
        )
        .route("/studies/{id}/summary", get(studies::get_summary))
        .route("/studies/{id}/figures/{name}", get(studies::get_figure))
        .route("/jobs", get(jobs::list_jobs))
        .route("/jobs/{id}", get(jobs::get_job).delete(jobs::delete_job))
        .route("/jobs/{id}/cancel", post(jobs::cancel_job));

    Router::new()
        .route("/healthz", get(health::healthz))
        .route("/readyz", get(health::readyz))
        .route("/metrics", get(health::metrics_endpoint))
        .nest("/v1", v1)
        .merge(SwaggerUi::new("/docs").url("/api/openapi.json", openapi::api_doc()))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .with_state(state)
        .layer(DefaultBodyLimit::max(body_limit))
        .layer(axum::middleware::from_fn(health::track_requests))
        .layer(axum::middleware::from_fn_with_state(
            timeout,
            limits::request_timeout,
        ))
        .layer(PropagateRequestIdLayer::x_request_id())
        .layer(
            TraceLayer::new_for_http().make_span_with(|req: &Request<_>| {
                let id = req
                    .headers()
                    .get("x-request-id")
                    .and_then(|v| v.to_str().ok())
                    .unwrap_or("-");
                tracing::info_span!("request", id = %id, method = %req.method(), uri = %req.uri())
            }),
        )
        .layer(SetRequestIdLayer::x_request_id(MakeRequestUuid))
        .layer(CatchPanicLayer::custom(
            |_: Box<dyn std::any::Any + Send>| {
                use axum::response::IntoResponse;
                ApiError::internal(anyhow::anyhow!("handler panicked")).into_response()
            },
        ))
}

async fn not_found(uri: axum::http::Uri) -> ApiError {
    ApiError::NotFound {
        what: "route",
        id: uri.path().to_string(),
    }
}

async fn method_not_allowed() -> ApiError {
    ApiError::MethodNotAllowed
}
