//! The HTTP edge: the axum router, handlers, DTOs (serde + utoipa) and the
//! one error type. A handler extracts, validates into a domain value, calls
//! the store, the core or the queue, and maps the result; the SQL lives in
//! [`crate::store`], the numerics in [`crate::core`].

pub mod auth;
pub mod bounds;
pub mod dashboard;
pub mod datasets;
pub mod error;
pub mod etag;
pub mod events;
pub mod experiments;
pub mod extract;
pub mod flat;
pub mod guard;
pub mod health;
pub mod jobs;
pub mod limits;
pub mod list;
pub mod models;
pub mod openapi;
pub mod options;
pub mod policies;
pub mod prediction;
pub mod relations;
pub mod server;
pub mod studies;
pub mod validate;
pub mod wire;

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::http::Request;
use metrics_exporter_prometheus::PrometheusHandle;
use tokio::sync::Notify;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::TraceLayer;
use utoipa_axum::router::OpenApiRouter;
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
    /// The bearer tokens (none: the API is open).
    pub tokens: Arc<auth::Tokens>,
    /// Rebuilt models, shared with the workers.
    pub models: crate::jobs::models::ModelCache,
    /// Slots of the heavy synchronous computations (predict, act).
    pub heavy: limits::Heavy,
    /// Slots of the open job event streams.
    pub event_streams: limits::Heavy,
}

impl AppState {
    /// Tells the workers a job is waiting.
    pub fn job_enqueued(&self) {
        self.wake.notify_waiters();
    }
}

/// Every operation of the API, registered with its OpenAPI description
/// (utoipa-axum): the router serves exactly the paths and methods the
/// document lists, so a test generated from [`openapi::api_doc`] covers
/// every route.
pub fn api_routes() -> OpenApiRouter<AppState> {
    use utoipa::OpenApi;
    use utoipa_axum::routes;
    OpenApiRouter::with_openapi(openapi::ApiDoc::openapi())
        .routes(routes!(health::healthz))
        .routes(routes!(health::readyz))
        .routes(routes!(health::metrics_endpoint))
        .routes(routes!(datasets::create_dataset, datasets::list_datasets))
        .routes(routes!(datasets::get_dataset, datasets::delete_dataset))
        .routes(routes!(datasets::create_rollout, datasets::list_rollouts))
        .routes(routes!(datasets::get_rollout, datasets::delete_rollout))
        .routes(routes!(models::create_model, models::list_models))
        .routes(routes!(models::get_model, models::delete_model))
        .routes(routes!(models::predict))
        .routes(routes!(policies::optimize))
        .routes(routes!(policies::list_policies))
        .routes(routes!(policies::get_policy, policies::delete_policy))
        .routes(routes!(policies::act))
        .routes(routes!(
            experiments::create_experiment,
            experiments::list_experiments
        ))
        .routes(routes!(
            experiments::get_experiment,
            experiments::delete_experiment
        ))
        .routes(routes!(experiments::get_report))
        .routes(routes!(experiments::get_plot))
        .routes(routes!(studies::create_study, studies::list_studies))
        .routes(routes!(studies::get_study, studies::delete_study))
        .routes(routes!(studies::get_summary))
        .routes(routes!(studies::get_figure))
        .routes(routes!(jobs::list_jobs))
        .routes(routes!(jobs::get_job, jobs::delete_job))
        .routes(routes!(jobs::cancel_job))
        .routes(routes!(events::job_events))
}

/// The whole API: routes, Swagger UI at `/docs`, and the layers (request
/// ids, tracing spans, metrics, timeout, auth, upload budget, body limit,
/// panic → 500).
pub fn router(state: AppState) -> Router {
    let body_limit = state.config.max_body_bytes;
    let timeout = state.config.request_timeout();
    let (api, _) = api_routes().split_for_parts();
    Router::new()
        .merge(api)
        .merge(dashboard::routes())
        .merge(
            SwaggerUi::new("/docs").url("/api/openapi.json", openapi::api_doc_for(&state.config)),
        )
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .with_state(state.clone())
        .layer(DefaultBodyLimit::max(body_limit))
        .layer(axum::middleware::from_fn_with_state(
            limits::UploadBudget::new(state.config.max_upload_buffer_bytes, body_limit),
            limits::upload_budget,
        ))
        .layer(axum::middleware::from_fn_with_state(
            state,
            guard::require_token,
        ))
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
