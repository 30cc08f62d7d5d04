//! The OpenAPI 3.1 document, generated from the handlers and DTOs. The
//! committed `api/openapi.json` must equal [`openapi_json`]; the test
//! `tests/openapi.rs` fails when it is stale. Regenerate with
//! `cargo run -- openapi > api/openapi.json`.

use utoipa::OpenApi;

use super::error::{ErrorBody, ErrorDetail};
use super::{datasets, experiments, health, jobs, models, policies, studies};

#[derive(OpenApi)]
#[openapi(
    info(title = "pilcod", description = "Gaussian-process dynamics models with known position–velocity relations, and PILCO policy search, as a service."),
    paths(
        health::healthz, health::readyz, health::metrics_endpoint,
        datasets::create_dataset, datasets::list_datasets, datasets::get_dataset,
        datasets::create_rollout, datasets::list_rollouts, datasets::get_rollout,
        models::create_model, models::get_model, models::predict,
        policies::optimize, policies::get_policy, policies::act,
        experiments::create_experiment, experiments::get_experiment, experiments::get_report, experiments::get_plot,
        studies::create_study, studies::list_studies, studies::get_study, studies::get_summary, studies::get_figure,
        jobs::list_jobs, jobs::get_job, jobs::cancel_job,
    ),
    components(schemas(ErrorBody, ErrorDetail)),
    tags(
        (name = "health", description = "Liveness, readiness, metrics"),
        (name = "datasets", description = "System descriptions and their rollouts"),
        (name = "models", description = "GP dynamics models: train, import, predict"),
        (name = "policies", description = "PILCO policy search; evaluate a policy on a state"),
        (name = "experiments", description = "Learning loops on the built-in simulators"),
        (name = "studies", description = "Many learning loops compared (seeds × methods × Σ_κ options), as `pilcod study`"),
        (name = "jobs", description = "The durable job queue"),
    )
)]
pub struct ApiDoc;

pub fn api_doc() -> utoipa::openapi::OpenApi {
    let mut doc = ApiDoc::openapi();
    doc.info.version = env!("CARGO_PKG_VERSION").to_string();
    doc
}

/// The document as committed in `api/openapi.json` (pretty, newline-terminated).
pub fn openapi_json() -> String {
    let mut s = api_doc()
        .to_pretty_json()
        .unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
    s.push('\n');
    s
}
