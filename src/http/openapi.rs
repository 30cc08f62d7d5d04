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
    document(config).0
}

/// [`api_doc_for`], and the targets of [`with_shapes`] it did not find.
fn document(config: &Config) -> (utoipa::openapi::OpenApi, Vec<String>) {
    let (_, mut doc) = super::api_routes().split_for_parts();
    doc.info.version = env!("CARGO_PKG_VERSION").to_string();
    add_common_responses(&mut doc);
    for (name, rule) in rules() {
        with_one_of(&mut doc, name, rule);
    }
    let (doc, mut missing) = with_former_sigma_kappa(doc);
    let (doc, more) = with_limits(doc, &bounds::documented(config));
    missing.extend(more);
    let (doc, more) = with_shapes(doc, config);
    missing.extend(more);
    (doc, missing)
}

/// Schemas whose deserializer takes no field but theirs (a tagged enum's
/// `deny_unknown_fields`, a hand-written `Deserialize`) where the derive
/// does not say so: the component itself when it is an object, else each
/// object among its `oneOf`, gets `additionalProperties: false`.
pub const CLOSED: [&str; 5] = [
    "CostDto",
    "SigmaKappaDto",
    "SparseDto",
    "GaussianInputDto",
    "EvaluationDto",
];

/// The `[T; 2]` fields (serde takes exactly two items): the array schemas,
/// as JSON pointers below `/components/schemas`, that get `minItems` and
/// `maxItems` 2, and `uniqueItems` (a pair's position and velocity are two
/// states; a range's lo < hi).
pub const PAIRS: [&str; 5] = [
    "CreateDataset/properties/position_velocity_pairs/items",
    "DatasetDto/properties/position_velocity_pairs/items",
    "CreateModel/allOf/0/properties/pairs/items",
    "ModelDto/properties/pairs/items",
    "ActionBoundDto/oneOf/1",
];

/// State (or action) indices of requests: at most `--max-dim` − 1, the
/// largest index any dataset has (whether it is one of the dataset's or
/// the model's is a cross-field rule the document cannot state).
pub const INDICES: [&str; 9] = [
    "CreateDataset/properties/angle_states/items",
    "CreateDataset/properties/position_velocity_pairs/items/items",
    "CreateModel/allOf/0/properties/pairs/items/items",
    "CostDto/oneOf/0/properties/angles/items",
    "CostDto/oneOf/1/properties/angle",
    "CostDto/oneOf/1/properties/base",
    "CostDto/oneOf/3/properties/angle",
    "RelationDto/oneOf/2/properties/learned/properties/states/items",
    "RelationDto/oneOf/2/properties/learned/properties/actions/items",
];

/// Lists whose validator refuses a repeated entry that JSON equality
/// finds (indices, enum names): `uniqueItems`.
pub const UNIQUE: [&str; 3] = [
    "CreateDataset/properties/angle_states",
    "CostDto/oneOf/0/properties/angles",
    "CreateStudy/properties/methods",
];

/// Integers whose only bound the document can state is their type's (the
/// validator's, at most the machine's cores, is not the same on every
/// machine, as the committed document is): at most `usize::MAX`, where
/// the deserializer stops.
pub const MACHINE_BOUND: [&str; 1] = ["CreateStudy/properties/threads"];

/// Seeds: int64, at most `wire::MAX_SEED` (2^63 − 1).
pub const SEEDS: [&str; 4] = [
    "CreateExperiment/properties/seed",
    "CreateStudy/properties/first_seed",
    "PolicySpecDto/properties/seed",
    "SparseDto/properties/seed",
];

/// Where a string's `pattern` is what its parser takes (below
/// `/components/schemas`).
pub const PATTERNS: [(&str, &str); 3] = [
    (
        "SigmaKappaDto/oneOf/0",
        super::options::SIGMA_KAPPA_TEXT_PATTERN,
    ),
    (
        "CreateDataset/properties/name",
        super::validate::NAME_PATTERN,
    ),
    (
        "CreateDataset/properties/state_names/items",
        super::validate::NAME_PATTERN,
    ),
];

/// Rules across a request's fields that the derive cannot state, each a
/// `oneOf` (or `anyOf`) of the field combinations the handler takes: the
/// component becomes its derived schema `allOf` the rule ([`with_one_of`]).
fn rules() -> [(&'static str, utoipa::openapi::schema::Schema); 3] {
    [
        (
            "CreateRollout",
            super::datasets::CreateRollout::shape_schema(),
        ),
        (
            "PredictRequest",
            super::models::PredictRequest::shape_schema(),
        ),
        ("CreateModel", super::models::CreateModel::shape_schema()),
    ]
}

/// Makes the component `name` its derived schema `allOf` `rule`; a
/// missing component is reported by [`with_shapes`].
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

/// The JSON pointer of `property` of the component `schema`: under its
/// derived part when [`with_one_of`] made it an `allOf`.
pub fn property_pointer(doc: &Value, schema: &str, property: &str) -> String {
    let base = format!("/components/schemas/{schema}");
    if doc.pointer(&format!("{base}/allOf/0")).is_some() {
        format!("{base}/allOf/0/properties/{property}")
    } else {
        format!("{base}/properties/{property}")
    }
}

/// Writes [`CLOSED`], [`PAIRS`], [`UNIQUE`], [`INDICES`],
/// [`SEEDS`], [`MACHINE_BOUND`], [`PATTERNS`] and the bound
/// ±`validate::MAX_ABS` of every other number a request body reaches into the document (through
/// its JSON form, as [`with_limits`]); also returns the targets it did not
/// find (a renamed field or variant), which the tests refuse.
fn with_shapes(
    doc: utoipa::openapi::OpenApi,
    config: &Config,
) -> (utoipa::openapi::OpenApi, Vec<String>) {
    let mut missing = Vec::new();
    let Ok(mut v) = serde_json::to_value(&doc) else {
        return (doc, vec!["the document as JSON".into()]);
    };
    let schema = |name: &str| format!("/components/schemas/{name}");
    let is_object = |o: &serde_json::Map<String, Value>| {
        o.get("type") == Some(&Value::from("object")) || o.contains_key("properties")
    };
    for (name, _) in rules() {
        let rule = |of: &str| v.pointer(&schema(&format!("{name}/allOf/1/{of}")));
        if rule("oneOf").or(rule("anyOf")).is_none() {
            missing.push(format!("{name} (derived allOf a oneOf or anyOf rule)"));
        }
    }
    for name in CLOSED {
        let Some(Value::Object(o)) = v.pointer_mut(&schema(name)) else {
            missing.push(name.to_string());
            continue;
        };
        if is_object(o) {
            o.insert("additionalProperties".into(), Value::Bool(false));
        } else if let Some(Value::Array(items)) = o.get_mut("oneOf") {
            for item in items {
                if let Value::Object(i) = item
                    && is_object(i)
                {
                    i.insert("additionalProperties".into(), Value::Bool(false));
                }
            }
        } else {
            missing.push(format!("{name} (an object or a oneOf)"));
        }
    }
    for pointer in PAIRS {
        match v.pointer_mut(&schema(pointer)) {
            Some(Value::Object(o)) if o.get("type") == Some(&Value::from("array")) => {
                o.insert("minItems".into(), Value::from(2));
                o.insert("maxItems".into(), Value::from(2));
                o.insert("uniqueItems".into(), Value::Bool(true));
            }
            _ => missing.push(format!("{pointer} (an array)")),
        }
    }
    let is_integer = |o: &serde_json::Map<String, Value>| match o.get("type") {
        Some(Value::String(t)) => t == "integer",
        Some(Value::Array(ts)) => ts.contains(&Value::from("integer")),
        _ => false,
    };
    let is_array = |o: &serde_json::Map<String, Value>| match o.get("type") {
        Some(Value::String(t)) => t == "array",
        Some(Value::Array(ts)) => ts.contains(&Value::from("array")),
        _ => false,
    };
    for pointer in UNIQUE {
        match v.pointer_mut(&schema(pointer)) {
            Some(Value::Object(o)) if is_array(o) => {
                o.insert("uniqueItems".into(), Value::Bool(true));
            }
            _ => missing.push(format!("{pointer} (an array)")),
        }
    }
    let last_index = config.max_dim.saturating_sub(1);
    for (pointers, max) in [
        (&INDICES[..], last_index as u64),
        (&SEEDS[..], super::wire::MAX_SEED),
        (&MACHINE_BOUND[..], usize::MAX as u64),
    ] {
        for pointer in pointers {
            match v.pointer_mut(&schema(pointer)) {
                Some(Value::Object(o)) if is_integer(o) => {
                    o.insert("maximum".into(), Value::from(max));
                }
                _ => missing.push(format!("{pointer} (an integer)")),
            }
        }
    }
    bound_request_numbers(&mut v, super::validate::MAX_ABS);
    for (pointer, pattern) in PATTERNS {
        match v.pointer_mut(&schema(pointer)) {
            Some(Value::Object(o)) if o.get("type") == Some(&Value::from("string")) => {
                o.insert("pattern".into(), Value::from(pattern));
            }
            _ => missing.push(format!("{pointer} (a string)")),
        }
    }
    with_loop_sigma_kappa(&mut v, &mut missing);
    match serde_json::from_value(v) {
        Ok(doc) => (doc, missing),
        Err(e) => {
            missing.push(format!("the document back from JSON: {e}"));
            (doc, missing)
        }
    }
}

/// `SigmaKappaDto`'s deprecated former shape (`{"fixed_std": [σ…]}`,
/// `{"inflate": f}`, `{}`) takes at most one of its two fields
/// (`SigmaKappaDto::check`; a `null` one is absent): its variant becomes
/// an `anyOf` of the two closed objects with `inflate`, or `fixed_std`,
/// null or absent. Before [`with_limits`], whose targets are the fields'
/// places in the branches. Returns what it did not find.
fn with_former_sigma_kappa(
    doc: utoipa::openapi::OpenApi,
) -> (utoipa::openapi::OpenApi, Vec<String>) {
    let Ok(mut v) = serde_json::to_value(&doc) else {
        return (doc, vec!["the document as JSON".into()]);
    };
    let pointer = "/components/schemas/SigmaKappaDto/oneOf/4";
    let former = v.pointer_mut(pointer);
    let fields = former
        .as_ref()
        .and_then(|f| {
            Some((
                f.pointer("/properties/fixed_std")?,
                f.pointer("/properties/inflate")?,
            ))
        })
        .map(|(a, b)| (a.clone(), b.clone()));
    let (Some(former), Some((fixed_std, inflate))) = (former, fields) else {
        return (doc, vec![format!("{pointer} (fixed_std and inflate)")]);
    };
    let null = serde_json::json!({"type": "null"});
    let branch = |fixed_std: &Value, inflate: &Value| {
        serde_json::json!({
            "type": "object",
            "properties": {"fixed_std": fixed_std, "inflate": inflate},
            "additionalProperties": false,
        })
    };
    *former = serde_json::json!({
        "description": former.get("description").cloned().unwrap_or_default(),
        "anyOf": [branch(&fixed_std, &null), branch(&null, &inflate)],
    });
    match serde_json::from_value(v) {
        Ok(doc) => (doc, vec![]),
        Err(e) => (doc, vec![format!("the document back from JSON: {e}")]),
    }
}

/// The component of experiments' and studies' Σ_κ
/// (`SigmaKappaDto::check_one`): the one shape of `SigmaKappaDto`, taking
/// one value for every reconstructed state, so that its lists
/// (`{"variance": [v]}`, the deprecated `{"fixed_std": [σ]}`) hold one
/// item (one value per state is for `POST /v1/models`).
pub const LOOP_SIGMA_KAPPA: &str = "LoopSigmaKappaDto";

/// The request fields (below `/components/schemas`) that take
/// [`LOOP_SIGMA_KAPPA`] instead of `SigmaKappaDto`.
pub const LOOP_SIGMA_KAPPA_FIELDS: [&str; 2] = [
    "CreateExperiment/properties/sigma_kappa/oneOf/0",
    "CreateStudy/properties/sigma_kappa/items",
];

/// Adds [`LOOP_SIGMA_KAPPA`], a copy of the finished `SigmaKappaDto`
/// (limits, pattern, closed objects) whose lists get `maxItems: 1`, and
/// points [`LOOP_SIGMA_KAPPA_FIELDS`] at it; reports what it did not find.
fn with_loop_sigma_kappa(v: &mut Value, missing: &mut Vec<String>) {
    let schema = |name: &str| format!("/components/schemas/{name}");
    let (Some(mut kappa), Some(mut many)) = (
        v.pointer(&schema("SigmaKappaDto")).cloned(),
        v.pointer(&schema("OneOrMany")).cloned(),
    ) else {
        missing.push("SigmaKappaDto and OneOrMany (for LoopSigmaKappaDto)".into());
        return;
    };
    let is_array = |o: &serde_json::Map<String, Value>| match o.get("type") {
        Some(Value::String(t)) => t == "array",
        Some(Value::Array(ts)) => ts.contains(&Value::from("array")),
        _ => false,
    };
    let mut one_item = |x: Option<&mut Value>, name: &str| match x {
        Some(Value::Object(o)) if is_array(o) => {
            o.insert("maxItems".into(), Value::from(1));
        }
        _ => missing.push(format!("{name} (an array, for LoopSigmaKappaDto)")),
    };
    one_item(many.pointer_mut("/oneOf/1"), "OneOrMany/oneOf/1");
    one_item(
        kappa.pointer_mut("/oneOf/4/anyOf/0/properties/fixed_std"),
        "SigmaKappaDto/oneOf/4/anyOf/0/properties/fixed_std",
    );
    many["description"] = Value::from("One number, or a list of that one number.");
    match kappa.pointer_mut("/oneOf/1") {
        Some(x)
            if x.pointer("/properties/variance/$ref")
                == Some(&Value::from("#/components/schemas/OneOrMany")) =>
        {
            x["description"] = Value::from(
                "`{\"variance\": v}` (or `[v]`): a fixed σ_κ² ≥ 0 (at most 1e6) for every \
                 reconstructed state.",
            );
            x["properties"]["variance"] = many;
        }
        _ => missing.push("SigmaKappaDto/oneOf/1/properties/variance (OneOrMany)".into()),
    }
    kappa["description"] = Value::from(
        "Σ_κ of a learning loop: the shapes of `SigmaKappaDto`, one value for every \
         reconstructed state, so a list (`{\"variance\": [v]}`, the deprecated \
         `{\"fixed_std\": [σ]}`) holds one item; one value per state is for `POST /v1/models`.",
    );
    if let Some(Value::Object(schemas)) = v.pointer_mut("/components/schemas") {
        schemas.insert(LOOP_SIGMA_KAPPA.into(), kappa);
    }
    for field in LOOP_SIGMA_KAPPA_FIELDS {
        match v.pointer_mut(&schema(field)) {
            Some(Value::Object(o))
                if o.get("$ref") == Some(&Value::from("#/components/schemas/SigmaKappaDto")) =>
            {
                o.insert(
                    "$ref".into(),
                    Value::from(format!("#/components/schemas/{LOOP_SIGMA_KAPPA}")),
                );
            }
            _ => missing.push(format!("{field} (a $ref to SigmaKappaDto)")),
        }
    }
}

/// Gives every number schema a request body reaches (through `$ref`s, so
/// the components it shares with responses too: those echo validated
/// input, e.g. a dataset's `action_bounds`) the bound ±`max_abs` that
/// `validate::number` enforces, where it states no tighter one.
fn bound_request_numbers(v: &mut Value, max_abs: f64) {
    fn refs(s: &Value, out: &mut Vec<String>) {
        match s {
            Value::Object(o) => {
                if let Some(Value::String(r)) = o.get("$ref") {
                    out.push(r.rsplit('/').next().unwrap_or_default().to_string());
                }
                o.values().for_each(|x| refs(x, out));
            }
            Value::Array(a) => a.iter().for_each(|x| refs(x, out)),
            _ => {}
        }
    }
    fn bound(s: &mut Value, max_abs: f64) {
        match s {
            Value::Object(o) => {
                let is_number = match o.get("type") {
                    Some(Value::String(t)) => t == "number",
                    Some(Value::Array(ts)) => ts.contains(&Value::from("number")),
                    _ => false,
                };
                if is_number {
                    if !o.contains_key("maximum") {
                        o.insert("maximum".into(), number(max_abs));
                    }
                    if !o.contains_key("minimum") && !o.contains_key("exclusiveMinimum") {
                        o.insert("minimum".into(), number(-max_abs));
                    }
                }
                for (k, x) in o.iter_mut() {
                    if !matches!(k.as_str(), "example" | "examples" | "default") {
                        bound(x, max_abs);
                    }
                }
            }
            Value::Array(a) => a.iter_mut().for_each(|x| bound(x, max_abs)),
            _ => {}
        }
    }
    // The components request bodies reach, transitively.
    let mut todo = Vec::new();
    if let Some(Value::Object(paths)) = v.get("paths") {
        for item in paths.values() {
            if let Value::Object(ops) = item {
                for op in ops.values() {
                    if let Some(body) = op.get("requestBody") {
                        refs(body, &mut todo);
                    }
                }
            }
        }
    }
    let mut seen = std::collections::BTreeSet::new();
    while let Some(name) = todo.pop() {
        if seen.insert(name.clone())
            && let Some(s) = v.pointer(&format!("/components/schemas/{name}"))
        {
            refs(s, &mut todo);
        }
    }
    for name in &seen {
        if let Some(s) = v.pointer_mut(&format!("/components/schemas/{name}")) {
            bound(s, max_abs);
        }
    }
    // Inline request-body schemas (none today; every body is a component).
    if let Some(Value::Object(paths)) = v.get_mut("paths") {
        for item in paths.values_mut() {
            if let Value::Object(ops) = item {
                for op in ops.values_mut() {
                    if let Some(body) = op.get_mut("requestBody") {
                        bound(body, max_abs);
                    }
                }
            }
        }
    }
}

/// Writes each documented limit into the schema or parameter it names
/// (through the JSON form of the document: the limits sit on leaf
/// schemas that utoipa's types spell differently per shape); also returns
/// the schema targets it did not find (a renamed field or variant), which
/// the tests refuse, as `tests/api/shape.rs` checks every limit's value in
/// the served document.
fn with_limits(
    doc: utoipa::openapi::OpenApi,
    limits: &[Documented],
) -> (utoipa::openapi::OpenApi, Vec<String>) {
    let mut missing = Vec::new();
    let Ok(mut v) = serde_json::to_value(&doc) else {
        return (doc, vec!["the document as JSON".into()]);
    };
    for l in limits {
        let value = number(l.value);
        let pointer = match l.target {
            Target::Property {
                schema,
                property,
                items,
            } => {
                let mut pointer = property_pointer(&v, schema, property);
                if items {
                    pointer.push_str("/items");
                }
                pointer
            }
            Target::Schema { pointer } => format!("/components/schemas/{pointer}"),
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
                continue;
            }
        };
        match v.pointer_mut(&pointer) {
            Some(Value::Object(o)) if o.contains_key("type") => {
                o.insert(l.keyword.name().to_string(), value);
            }
            _ => missing.push(format!("{pointer} (a typed schema, for {l:?})")),
        }
    }
    match serde_json::from_value(v) {
        Ok(doc) => (doc, missing),
        Err(e) => {
            missing.push(format!("the document back from JSON: {e}"));
            (doc, missing)
        }
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shape_target_is_in_the_document() {
        let (_, missing) = document(&Config::for_database("sqlite://pilcod.db"));
        assert!(missing.is_empty(), "not in the document: {missing:?}");
    }

    /// Every request DTO refuses unknown fields (`deny_unknown_fields` or a
    /// hand-written `Deserialize`), so every object schema a request body
    /// reaches must say `additionalProperties: false`, or a fuzzer's
    /// schema-valid extra field gets a 422. The one exception: the items of
    /// a cross-field rule ([`rules`]: `allOf` [derived, rule]), whose
    /// derived part is closed.
    #[test]
    fn every_request_object_is_closed() {
        let doc = serde_json::to_value(api_doc()).unwrap();
        let schemas = &doc["components"]["schemas"];
        let mut open = Vec::new();
        let mut seen = std::collections::BTreeSet::new();
        let mut stack: Vec<(String, &Value)> = Vec::new();
        for (path, item) in doc["paths"].as_object().unwrap() {
            for (method, op) in item.as_object().unwrap() {
                if let Some(content) = op.pointer("/requestBody/content")
                    && let Some(c) = content.as_object()
                {
                    for body in c.values() {
                        stack.push((format!("{method} {path}"), &body["schema"]));
                    }
                }
            }
        }
        while let Some((at, s)) = stack.pop() {
            match s {
                Value::Object(o) => {
                    if let Some(Value::String(r)) = o.get("$ref") {
                        let name = r.rsplit('/').next().unwrap().to_string();
                        if seen.insert(name.clone()) {
                            stack.push((name.clone(), &schemas[&name]));
                        }
                        continue;
                    }
                    let object = o.get("type") == Some(&Value::from("object"))
                        || o.contains_key("properties");
                    if object && o.get("additionalProperties") != Some(&Value::Bool(false)) {
                        open.push(at.clone());
                    }
                    for (k, v) in o {
                        if k == "allOf" {
                            // [derived, rule]: only the derived part.
                            if let Some(first) = v.get(0) {
                                stack.push((format!("{at}/allOf/0"), first));
                            }
                        } else if k == "properties" {
                            for (p, ps) in v.as_object().unwrap() {
                                stack.push((format!("{at}.{p}"), ps));
                            }
                        } else if !matches!(k.as_str(), "example" | "examples" | "default") {
                            stack.push((format!("{at}/{k}"), v));
                        }
                    }
                }
                Value::Array(a) => {
                    for (i, x) in a.iter().enumerate() {
                        stack.push((format!("{at}[{i}]"), x));
                    }
                }
                _ => {}
            }
        }
        assert!(open.is_empty(), "open request objects: {open:?}");
    }
}
