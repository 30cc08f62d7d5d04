//! The OpenAPI 3.1 document, generated from the handlers and DTOs. The
//! committed `api/openapi.json` must equal [`openapi_json`]; the test
//! `tests/openapi.rs` fails when it is stale. Regenerate with
//! `cargo run -- openapi > api/openapi.json`.

use utoipa::OpenApi;

use super::error::{ErrorBody, ErrorDetail};

#[derive(OpenApi)]
#[openapi(
    info(title = "pilcod", description = "Gaussian-process dynamics models with known position–velocity relations, and PILCO policy search, as a service."),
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
    let (_, mut doc) = super::api_routes().split_for_parts();
    doc.info.version = env!("CARGO_PKG_VERSION").to_string();
    add_common_responses(&mut doc);
    doc
}

/// The error answers every operation of a kind can give, added to each
/// (a handler's own description of the same status wins):
/// 408 everywhere (the request timeout); 401 on `/v1` (bearer tokens);
/// 400, 413, 415, 422 with a JSON body; 404 with a path id; 400 with query
/// parameters; 503 + `Retry-After` on the heavy synchronous endpoints and
/// wherever a body is taken (the upload budget).
fn add_common_responses(doc: &mut utoipa::openapi::OpenApi) {
    use utoipa::openapi::path::ParameterIn;
    for (path, item) in doc.paths.paths.iter_mut() {
        let ops = [
            item.get.as_mut(),
            item.post.as_mut(),
            item.put.as_mut(),
            item.delete.as_mut(),
            item.patch.as_mut(),
        ];
        for op in ops.into_iter().flatten() {
            let params: Vec<ParameterIn> = op
                .parameters
                .iter()
                .flatten()
                .filter_map(|p| match p {
                    utoipa::openapi::RefOr::T(p) => Some(p.parameter_in.clone()),
                    utoipa::openapi::RefOr::Ref(_) => None,
                })
                .collect();
            let mut add = |status: &str, description: &str| {
                op.responses
                    .responses
                    .entry(status.to_string())
                    .or_insert_with(|| error_response(description));
            };
            add(
                "408",
                "The request took longer than `--request-timeout-secs` (a computation it started is stopped)",
            );
            if path.starts_with("/v1") {
                add(
                    "401",
                    "Missing or invalid bearer token (with `WWW-Authenticate`)",
                );
            }
            if params.iter().any(|p| matches!(p, ParameterIn::Path)) {
                add("404", "No such resource");
            }
            if params.iter().any(|p| matches!(p, ParameterIn::Query)) {
                add("400", "Invalid query parameter");
            }
            if op.request_body.is_some() {
                add("400", "Malformed JSON or not the JSON this endpoint takes");
                add("413", "Body larger than `--max-body-bytes`");
                add("415", "Body not `application/json`");
                add("422", "Invalid field (the message names it)");
            }
            let heavy = HEAVY_PATHS.contains(&path.as_str());
            let body = op.request_body.is_some();
            let busy = match (heavy, body) {
                (true, _) => Some(
                    "Busy: `--max-heavy-requests` computations already run (or large uploads \
                     fill `--max-upload-buffer-bytes`); retry after `Retry-After` seconds",
                ),
                (false, true) => Some(
                    "Busy: bodies over 1 MiB being read at once fill `--max-upload-buffer-bytes`; \
                     retry after `Retry-After` seconds",
                ),
                (false, false) => None,
            };
            if let Some(description) = busy {
                op.responses
                    .responses
                    .entry("503".to_string())
                    .or_insert_with(|| busy_response(description));
            }
        }
    }
}

/// Synchronous endpoints that compute (bounded in number at once).
pub const HEAVY_PATHS: [&str; 2] = ["/v1/models/{id}/predict", "/v1/policies/{id}/act"];

fn error_response(description: &str) -> utoipa::openapi::RefOr<utoipa::openapi::Response> {
    use utoipa::openapi::{ContentBuilder, Ref, ResponseBuilder};
    ResponseBuilder::new()
        .description(description)
        .content(
            "application/json",
            ContentBuilder::new()
                .schema(Some(Ref::from_schema_name("ErrorBody")))
                .build(),
        )
        .build()
        .into()
}

/// A 503 in the error shape with its `Retry-After` header.
fn busy_response(description: &str) -> utoipa::openapi::RefOr<utoipa::openapi::Response> {
    use utoipa::openapi::header::HeaderBuilder;
    use utoipa::openapi::schema::{ObjectBuilder, Type};
    use utoipa::openapi::{ContentBuilder, Ref, ResponseBuilder};
    ResponseBuilder::new()
        .description(description)
        .header(
            "Retry-After",
            HeaderBuilder::new()
                .schema(Some(
                    ObjectBuilder::new()
                        .schema_type(Type::Integer)
                        .minimum(Some(1)),
                ))
                .description(Some("Seconds to wait before retrying"))
                .build(),
        )
        .content(
            "application/json",
            ContentBuilder::new()
                .schema(Some(Ref::from_schema_name("ErrorBody")))
                .build(),
        )
        .build()
        .into()
}

/// The document as committed in `api/openapi.json` (pretty, newline-terminated).
pub fn openapi_json() -> String {
    let mut s = api_doc()
        .to_pretty_json()
        .unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
    s.push('\n');
    s
}
