//! The OpenAPI 3.1 document, generated from the handlers and DTOs. The
//! committed `api/openapi.json` must equal [`openapi_json`]; the test
//! `tests/openapi.rs` fails when it is stale. Regenerate with
//! `cargo run -- openapi > api/openapi.json`.

use serde_json::Value;
use utoipa::OpenApi;

use super::bounds::{self, Documented, Target};
use super::error::{ErrorBody, ErrorDetail};
use crate::config::Config;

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

/// The document of a server with the default configuration (the committed
/// `api/openapi.json`; `PILCOD_*` variables that change a `--max-*` limit
/// change it too, as they change what the server enforces).
pub fn api_doc() -> utoipa::openapi::OpenApi {
    api_doc_for(&Config::for_database("sqlite://pilcod.db"))
}

/// The document of a server with `config`: its numeric limits are the
/// ones that server enforces ([`bounds::documented`]).
pub fn api_doc_for(config: &Config) -> utoipa::openapi::OpenApi {
    let (_, mut doc) = super::api_routes().split_for_parts();
    doc.info.version = env!("CARGO_PKG_VERSION").to_string();
    with_one_of(
        &mut doc,
        "CreateRollout",
        super::datasets::CreateRollout::shape_schema(),
    );
    add_common_responses(&mut doc);
    with_limits(doc, &bounds::documented(config))
}

/// Makes the component `name` its derived schema `allOf` `rule`: a rule
/// across its fields that the derive cannot state.
fn with_one_of(
    doc: &mut utoipa::openapi::OpenApi,
    name: &str,
    rule: utoipa::openapi::schema::Schema,
) {
    use utoipa::openapi::schema::AllOfBuilder;
    let Some(components) = doc.components.as_mut() else {
        return;
    };
    if let Some(derived) = components.schemas.remove(name) {
        let all = AllOfBuilder::new().item(derived).item(rule).build();
        let all = utoipa::openapi::RefOr::T(utoipa::openapi::schema::Schema::AllOf(all));
        components.schemas.insert(name.to_string(), all);
    }
}

/// Writes each documented limit into the schema or parameter it names
/// (through the JSON form of the document: the limits sit on leaf
/// schemas that utoipa's types spell differently per shape). A target the
/// document lacks is skipped; `tests/api/shape.rs` checks every limit is
/// in the document.
fn with_limits(doc: utoipa::openapi::OpenApi, limits: &[Documented]) -> utoipa::openapi::OpenApi {
    let Ok(mut v) = serde_json::to_value(&doc) else {
        return doc;
    };
    for l in limits {
        let value = number(l.value);
        match l.target {
            Target::Property {
                schema,
                property,
                items,
            } => {
                let mut pointer = format!("/components/schemas/{schema}/properties/{property}");
                if items {
                    pointer.push_str("/items");
                }
                if let Some(Value::Object(o)) = v.pointer_mut(&pointer) {
                    o.insert(l.keyword.name().to_string(), value);
                }
            }
            Target::Query { name } => {
                let Some(Value::Object(paths)) = v.get_mut("paths") else {
                    continue;
                };
                for item in paths.values_mut() {
                    let Value::Object(ops) = item else { continue };
                    for op in ops.values_mut() {
                        let Some(Value::Array(params)) = op.get_mut("parameters") else {
                            continue;
                        };
                        for p in params {
                            if p["name"] == name
                                && p["in"] == "query"
                                && let Some(Value::Object(s)) = p.get_mut("schema")
                            {
                                s.insert(l.keyword.name().to_string(), value.clone());
                            }
                        }
                    }
                }
            }
        }
    }
    serde_json::from_value(v).unwrap_or(doc)
}

/// A limit as a JSON number: an integer when it is one.
fn number(x: f64) -> Value {
    if x.fract() == 0.0 && x.abs() < 9.0e15 {
        Value::from(x as i64)
    } else {
        Value::from(x)
    }
}

/// The error answers every operation of a kind can give, added to each
/// (a handler's own description of the same status wins), from the
/// router's own list of paths and methods:
/// 405 + `Allow` everywhere (the path's other methods), 408 everywhere
/// (the request timeout), 503 + `Retry-After` everywhere (the connection
/// cap; on the heavy synchronous endpoints also their slots, wherever a
/// body is taken also the upload budget); 401 on `/v1` and `/metrics`
/// (bearer tokens; `/metrics` with `--metrics-auth`), 403 on `/v1`'s
/// writing operations (a read-only token, or a cookie from another
/// origin); 400, 413, 415, 422 with a JSON body; 404 with a path id; 400
/// with query parameters.
fn add_common_responses(doc: &mut utoipa::openapi::OpenApi) {
    use utoipa::openapi::path::ParameterIn;
    for (path, item) in doc.paths.paths.iter_mut() {
        let allow = allowed_methods(item).join(", ");
        let ops = [
            ("GET", item.get.as_mut()),
            ("POST", item.post.as_mut()),
            ("PUT", item.put.as_mut()),
            ("DELETE", item.delete.as_mut()),
            ("PATCH", item.patch.as_mut()),
        ];
        for (method, op) in ops.into_iter().filter_map(|(m, op)| op.map(|op| (m, op))) {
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
                if method != "GET" {
                    add(
                        "403",
                        "A read-only token, or a token cookie sent from another origin",
                    );
                }
            }
            if path == "/metrics" {
                add(
                    "401",
                    "Missing or invalid bearer token (with `WWW-Authenticate`), with `--metrics-auth`",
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
                (true, _) => {
                    "Busy: `--max-heavy-requests` computations already run, large uploads \
                     fill `--max-upload-buffer-bytes`, or `--max-connections` connections are \
                     open; retry after `Retry-After` seconds"
                }
                (false, true) => {
                    "Busy: bodies over 1 MiB being read at once fill \
                     `--max-upload-buffer-bytes`, or `--max-connections` connections are open; \
                     retry after `Retry-After` seconds"
                }
                (false, false) => {
                    "Busy: `--max-connections` connections are open; retry after \
                     `Retry-After` seconds"
                }
            };
            // A handler's own 503 of being busy gets the header too (`/readyz`'s
            // 503 is "not ready", without one).
            match op.responses.responses.entry("503".to_string()) {
                std::collections::btree_map::Entry::Vacant(v) => {
                    v.insert(busy_response(busy));
                }
                std::collections::btree_map::Entry::Occupied(mut o) => {
                    if let utoipa::openapi::RefOr::T(r) = o.get_mut()
                        && path != "/readyz"
                    {
                        r.headers
                            .entry("Retry-After".to_string())
                            .or_insert_with(|| retry_after_header().into());
                    }
                }
            }
            op.responses
                .responses
                .entry("405".to_string())
                .or_insert_with(|| method_not_allowed_response(&allow));
        }
    }
}

/// The methods the router answers on a path item: its operations, and
/// HEAD wherever GET is (axum answers HEAD with GET's handler).
pub fn allowed_methods(item: &utoipa::openapi::PathItem) -> Vec<&'static str> {
    let mut out = Vec::new();
    for (method, on) in [
        ("GET", item.get.is_some()),
        ("HEAD", item.get.is_some() || item.head.is_some()),
        ("POST", item.post.is_some()),
        ("PUT", item.put.is_some()),
        ("DELETE", item.delete.is_some()),
        ("PATCH", item.patch.is_some()),
    ] {
        if on {
            out.push(method);
        }
    }
    out
}

/// A 405 in the error shape with the `Allow` header the router sends.
fn method_not_allowed_response(allow: &str) -> utoipa::openapi::RefOr<utoipa::openapi::Response> {
    use utoipa::openapi::header::HeaderBuilder;
    use utoipa::openapi::schema::{ObjectBuilder, Type};
    error_body(&format!(
        "Method not allowed on this path; `Allow` lists the ones it takes ({allow})"
    ))
    .header(
        "Allow",
        HeaderBuilder::new()
            .schema(Some(
                ObjectBuilder::new()
                    .schema_type(Type::String)
                    .examples([allow.to_string()]),
            ))
            .description(Some(format!("The methods this path takes: {allow}")))
            .build(),
    )
    .build()
    .into()
}

/// Synchronous endpoints that compute (bounded in number at once).
pub const HEAVY_PATHS: [&str; 2] = ["/v1/models/{id}/predict", "/v1/policies/{id}/act"];

fn error_response(description: &str) -> utoipa::openapi::RefOr<utoipa::openapi::Response> {
    error_body(description).build().into()
}

/// A response in the one error shape (`ErrorBody`), to add headers to.
fn error_body(description: &str) -> utoipa::openapi::ResponseBuilder {
    use utoipa::openapi::{ContentBuilder, Ref, ResponseBuilder};
    ResponseBuilder::new().description(description).content(
        "application/json",
        ContentBuilder::new()
            .schema(Some(Ref::from_schema_name("ErrorBody")))
            .build(),
    )
}

/// The `Retry-After` header of a 503.
fn retry_after_header() -> utoipa::openapi::header::Header {
    use utoipa::openapi::header::HeaderBuilder;
    use utoipa::openapi::schema::{ObjectBuilder, Type};
    HeaderBuilder::new()
        .schema(Some(
            ObjectBuilder::new()
                .schema_type(Type::Integer)
                .minimum(Some(1)),
        ))
        .description(Some("Seconds to wait before retrying"))
        .build()
}

/// A 503 in the error shape with its `Retry-After` header.
fn busy_response(description: &str) -> utoipa::openapi::RefOr<utoipa::openapi::Response> {
    use utoipa::openapi::{ContentBuilder, Ref, ResponseBuilder};
    ResponseBuilder::new()
        .description(description)
        .header("Retry-After", retry_after_header())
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
