//! The server takes what its OpenAPI document says it takes (issue 14's
//! "done when": schemathesis with `-c all` reports nothing;
//! `scripts/schemathesis.sh` runs it). Each test here pins one place where
//! the two disagreed, the reference being JSON Schema 2020-12 as
//! schemathesis applies it: a request valid against the document is
//! accepted (or refused only for a rule the document states elsewhere), one
//! invalid against it is refused with a 4xx naming the field.

use serde_json::{Value, json};

use crate::helpers::{TestApp, spawn_app_with, trajectory};

async fn app() -> TestApp {
    spawn_app_with(|c| c.workers = Some(0)).await
}

/// The list paths of the served document (those taking `cursor`), with
/// `{id}` replaced by `ds`.
fn list_paths(doc: &Value, ds: &str) -> Vec<String> {
    doc["paths"]
        .as_object()
        .unwrap()
        .iter()
        .filter(|(_, item)| {
            item["get"]["parameters"]
                .as_array()
                .is_some_and(|ps| ps.iter().any(|p| p["name"] == "cursor"))
        })
        .map(|(path, _)| path.replace("{id}", ds))
        .collect()
}

/// A cursor is a position: the empty one is the first page, any string of
/// the documented pattern is accepted (one below every id gives an empty
/// page), anything else is a 400 naming `cursor`.
#[tokio::test]
async fn every_well_formed_cursor_is_a_position() {
    let app = app().await;
    let (_, doc) = app.get("/api/openapi.json").await;
    let ds = app.create_dataset().await;
    let paths = list_paths(&doc, &ds);
    assert!(paths.len() >= 7, "{paths:?}");
    let low = format!("c{}", "0".repeat(32));
    let high = format!("c{}", "f".repeat(32));
    for path in &paths {
        let param = doc["paths"]
            .as_object()
            .unwrap()
            .iter()
            .find(|(p, _)| p.replace("{id}", &ds) == *path)
            .and_then(|(_, item)| {
                item["get"]["parameters"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .find(|p| p["name"] == "cursor")
                    .cloned()
            })
            .unwrap();
        assert_eq!(
            param["schema"]["pattern"],
            pilcod::http::list::CURSOR_PATTERN,
            "{path}"
        );
        let (s, first) = app.get(path).await;
        assert_eq!(s, 200, "{path}: {first}");
        let (s, empty) = app.get(&format!("{path}?cursor=")).await;
        assert_eq!(s, 200, "{path}?cursor=: {empty}");
        assert_eq!(empty, first, "{path}: an empty cursor is none");
        let (s, b) = app.get(&format!("{path}?cursor={high}")).await;
        assert_eq!(s, 200, "{path}: {b}");
        let (s, b) = app.get(&format!("{path}?cursor={low}")).await;
        assert_eq!(s, 200, "{path}: {b}");
        assert_eq!(b["items"], json!([]), "{path}: nothing is older than id 0");
        for bad in [high.to_uppercase(), format!("{high}%0A"), "c".into()] {
            let (s, b) = app.get(&format!("{path}?cursor={bad}")).await;
            assert_eq!(s, 400, "{path}?cursor={bad}: {b}");
            assert!(
                b["error"]["message"].as_str().unwrap().contains("cursor"),
                "{b}"
            );
        }
    }
    app.shutdown().await;
}

/// The id filters are documented as UUIDs and `updated_since` as a
/// date-time: what the server parses them as.
#[tokio::test]
async fn query_filters_are_documented_as_what_they_parse() {
    let app = app().await;
    let (_, doc) = app.get("/api/openapi.json").await;
    let param = |path: &str, name: &str| -> Value {
        doc["paths"][path]["get"]["parameters"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["name"] == name)
            .unwrap()["schema"]
            .clone()
    };
    assert_eq!(param("/v1/models", "dataset_id")["format"], "uuid");
    assert_eq!(param("/v1/policies", "model_id")["format"], "uuid");
    assert_eq!(param("/v1/jobs", "updated_since")["format"], "date-time");
    let (s, b) = app
        .get("/v1/models?dataset_id=01a284ff-772f-77a9-a8ed-6bf8e9f59661")
        .await;
    assert_eq!(s, 200, "{b}");
    let (s, b) = app.get("/v1/jobs?updated_since=2026-01-01T00:00:00Z").await;
    assert_eq!(s, 200, "{b}");
    app.shutdown().await;
}

/// Objects are objects: serde's derived structs also read an array of
/// their fields in order; the document's `"type": "object"` does not.
#[tokio::test]
async fn request_objects_must_be_json_objects() {
    let app = app().await;
    let experiment = json!({"system": "pendulum", "method": "integral", "iterations": 1,
                            "horizon": 3});
    let study = json!({"system": "pendulum", "methods": ["integral"], "seeds": 1,
                       "iterations": 1, "horizon": 3});
    let with = |base: &Value, k: &str, v: Value| {
        let mut b = base.clone();
        b[k] = v;
        b
    };
    for (path, base) in [("/v1/experiments", &experiment), ("/v1/studies", &study)] {
        let (s, b) = app.post(path, base).await;
        assert_eq!(s, 202, "{path}: {b}");
        for field in ["train_budget", "policy_budget", "sparse"] {
            let (s, b) = app
                .post(path, &with(base, field, json!([null, null])))
                .await;
            assert_eq!(s, 422, "{path} {field}: {b}");
            let msg = b["error"]["message"].as_str().unwrap();
            assert!(msg.contains(field), "{path}: {msg}");
        }
        // The whole body as an array of the fields' values.
        let (s, b) = app.post(path, &json!(["pendulum", "integral", 1])).await;
        assert_eq!(s, 422, "{path}: {b}");
    }
    let ds = app.create_dataset().await;
    let (s, b) = app
        .post(
            "/v1/models",
            &json!({"dataset_id": ds, "method": "standard", "training": [10]}),
        )
        .await;
    assert_eq!(s, 422, "{b}");
    assert!(b["error"]["message"].as_str().unwrap().contains("training"));
    app.shutdown().await;
}

/// JSON Schema's integer is a number without a fractional part (`3.0`,
/// `3e0`), so every integer field takes one; `3.5` stays a 422 naming the
/// field.
#[tokio::test]
async fn integral_numbers_are_integers() {
    let app = app().await;
    let (s, b) = app
        .post_raw(
            "/v1/datasets",
            r#"{"name": "p", "state_dim": 2.0, "action_dim": 1e0, "dt": 0.1,
                "angle_states": [1.0], "position_velocity_pairs": [[1.0, 0.0]]}"#,
        )
        .await;
    assert_eq!(s, 201, "{b}");
    assert_eq!(b["state_dim"], 2, "{b}");
    let ds = b["id"].as_str().unwrap().to_string();
    let (s, b) = app
        .post(&format!("/v1/datasets/{ds}/rollouts"), &trajectory(20, 1))
        .await;
    assert_eq!(s, 201, "{b}");
    let m = app.import_standard_model(&ds).await;
    let predict = format!("/v1/models/{}/predict", m["id"].as_str().unwrap());
    let body = |h: &str| {
        format!(
            r#"{{"initial": {{"mean": [0.0, 0.0], "cov": [[0.01, 0.0], [0.0, 0.01]]}},
                 "horizon": {h}, "actions": [[0.0], [0.0], [0.0]]}}"#
        )
    };
    for h in ["3", "3.0", "3.000", "0.3e1"] {
        let (s, b) = app.post_raw(&predict, body(h)).await;
        assert_eq!(s, 200, "horizon {h}: {b}");
    }
    let (s, b) = app.post_raw(&predict, body("3.5")).await;
    assert_eq!(s, 422, "{b}");
    assert!(b["error"]["message"].as_str().unwrap().contains("horizon"));
    app.shutdown().await;
}

/// Seeds are `format: int64` in the document: at most 2^63 − 1.
#[tokio::test]
async fn seeds_stay_within_int64() {
    let app = app().await;
    let experiment = |seed: u64| {
        json!({"system": "pendulum", "method": "standard", "iterations": 1, "horizon": 3,
               "seed": seed})
    };
    let (s, b) = app
        .post("/v1/experiments", &experiment(i64::MAX as u64))
        .await;
    assert_eq!(s, 202, "{b}");
    let (s, b) = app
        .post("/v1/experiments", &experiment(i64::MAX as u64 + 1))
        .await;
    assert_eq!(s, 422, "{b}");
    assert!(b["error"]["message"].as_str().unwrap().contains("seed"));
    let (s, b) = app
        .post(
            "/v1/studies",
            &json!({"system": "pendulum", "methods": ["standard"], "seeds": 1,
                    "iterations": 1, "first_seed": i64::MAX as u64 + 1}),
        )
        .await;
    assert_eq!(s, 422, "{b}");
    assert!(
        b["error"]["message"]
            .as_str()
            .unwrap()
            .contains("first_seed")
    );
    app.shutdown().await;
}

/// `system` is the enumeration of the simulators the server knows.
#[tokio::test]
async fn systems_are_enumerated_from_the_simulators() {
    let app = app().await;
    let (_, doc) = app.get("/api/openapi.json").await;
    for schema in ["CreateExperiment", "CreateStudy"] {
        assert_eq!(
            doc["components"]["schemas"][schema]["properties"]["system"]["enum"],
            json!(pilcod::sim::SYSTEM_NAMES),
            "{schema}"
        );
    }
    app.shutdown().await;
}

/// Two rules across fields that the document states with an `anyOf`: the
/// deprecated Σ_κ form (`SigmaKappaDto`'s last variant) takes `fixed_std`
/// or `inflate`, not both, and an imported model (`hyperparameters`) takes
/// no `sparse` (`CreateModel` `allOf` the rule); a `null` field is absent,
/// as for serde. Each combination the document allows is accepted, each it
/// refuses is a 422 naming the field.
#[tokio::test]
async fn fields_that_exclude_each_other_are_an_any_of() {
    let app = app().await;
    let (_, doc) = app.get("/api/openapi.json").await;
    let branches = |p: &str| doc.pointer(p).and_then(Value::as_array).map(Vec::len);
    assert_eq!(
        branches("/components/schemas/SigmaKappaDto/oneOf/4/anyOf"),
        Some(2)
    );
    assert_eq!(
        branches("/components/schemas/CreateModel/allOf/1/anyOf"),
        Some(2)
    );
    for (sigma, ok) in [
        (json!({"fixed_std": [0.1], "inflate": null}), true),
        (json!({"fixed_std": null, "inflate": 2.0}), true),
        (json!({"fixed_std": null, "inflate": null}), true),
        (json!({}), true),
        (json!({"fixed_std": [0.1], "inflate": 2.0}), false),
    ] {
        let (s, b) = app
            .post(
                "/v1/experiments",
                &json!({"system": "pendulum", "method": "integral", "iterations": 1,
                        "horizon": 3, "sigma_kappa": sigma}),
            )
            .await;
        if ok {
            assert_eq!(s, 202, "{sigma}: {b}");
        } else {
            assert_eq!(s, 422, "{sigma}: {b}");
            let msg = b["error"]["message"].as_str().unwrap();
            assert!(msg.starts_with("sigma_kappa"), "{msg}");
        }
    }
    let ds = app.create_dataset().await;
    let (s, b) = app
        .post(&format!("/v1/datasets/{ds}/rollouts"), &trajectory(20, 1))
        .await;
    assert_eq!(s, 201, "{b}");
    let hyp = json!({"lengthscales": [1.0, 1.0, 1.0, 1.0], "signal_std": 1.0, "noise_std": 0.01});
    for (body, status) in [
        (json!({"hyperparameters": [hyp, hyp], "sparse": null}), 201),
        (
            json!({"hyperparameters": null, "sparse": {"inducing": 5}}),
            202,
        ),
        (
            json!({"hyperparameters": [hyp, hyp], "sparse": {"inducing": 5}}),
            422,
        ),
    ] {
        let mut req = json!({"dataset_id": ds, "method": "standard"});
        for (k, v) in body.as_object().unwrap() {
            req[k] = v.clone();
        }
        let (s, b) = app.post("/v1/models", &req).await;
        assert_eq!(s, status, "{body}: {b}");
        if status == 422 {
            let msg = b["error"]["message"].as_str().unwrap();
            assert!(msg.starts_with("sparse"), "{msg}");
        }
    }
    app.shutdown().await;
}

/// Every integer a request takes has a `maximum` in the document, so a
/// schema-valid number is never one the deserializer cannot hold (a study's
/// `threads`, 1.06e28, was a 422 `invalid_field` to a schema-valid request).
/// `threads` is at most the machine's cores, which the committed document
/// cannot state: its maximum is `usize::MAX`, where the value is the
/// validator's to refuse (naming it), and one beyond is refused too.
#[tokio::test]
async fn every_request_integer_has_a_maximum() {
    let app = app().await;
    let (_, doc) = app.get("/api/openapi.json").await;
    let threads = &doc["components"]["schemas"]["CreateStudy"]["properties"]["threads"];
    assert_eq!(threads["maximum"], json!(u64::MAX), "{threads}");
    let study = |threads: &str| {
        format!(
            r#"{{"system": "pendulum", "methods": ["integral"], "seeds": 1, "iterations": 1, "horizon": 3, "threads": {threads}}}"#
        )
    };
    for (threads, code) in [
        (u64::MAX.to_string(), "limit_exceeded"),
        ("18446744073709551616".to_string(), "invalid_field"),
        ("10584544398705567333233983488".to_string(), "invalid_field"),
    ] {
        let (s, b) = app.post_raw("/v1/studies", study(&threads)).await;
        assert_eq!(s, 422, "{threads}: {b}");
        assert_eq!(b["error"]["code"], code, "{threads}: {b}");
        assert!(
            b["error"]["message"].as_str().unwrap().contains("threads"),
            "{b}"
        );
    }
    // Every other integer of a request body: a maximum of its own.
    fn open_integers(s: &Value, at: &str, out: &mut Vec<String>) {
        match s {
            Value::Object(o) => {
                let t = &o.get("type").cloned().unwrap_or_default();
                let integer = t == "integer"
                    || t.as_array()
                        .is_some_and(|ts| ts.contains(&json!("integer")));
                if integer && !o.contains_key("maximum") {
                    out.push(at.to_string());
                }
                for (k, v) in o {
                    if !matches!(k.as_str(), "example" | "examples" | "default") {
                        open_integers(v, &format!("{at}/{k}"), out);
                    }
                }
            }
            Value::Array(a) => {
                for (i, v) in a.iter().enumerate() {
                    open_integers(v, &format!("{at}/{i}"), out);
                }
            }
            _ => {}
        }
    }
    fn refs(s: &Value, out: &mut Vec<String>) {
        match s {
            Value::Object(o) => {
                if let Some(Value::String(r)) = o.get("$ref") {
                    out.push(r.rsplit('/').next().unwrap().to_string());
                }
                o.values().for_each(|v| refs(v, out));
            }
            Value::Array(a) => a.iter().for_each(|v| refs(v, out)),
            _ => {}
        }
    }
    // The components request bodies reach.
    let mut todo = Vec::new();
    for item in doc["paths"].as_object().unwrap().values() {
        for op in item.as_object().unwrap().values() {
            refs(&op["requestBody"], &mut todo);
        }
    }
    let mut seen = std::collections::BTreeSet::new();
    let mut open = Vec::new();
    while let Some(name) = todo.pop() {
        if seen.insert(name.clone()) {
            let s = &doc["components"]["schemas"][&name];
            refs(s, &mut todo);
            // The cross-field rules' branches (`allOf/1`) restate a field's type only.
            open_integers(s.pointer("/allOf/0").unwrap_or(s), &name, &mut open);
        }
    }
    assert!(seen.len() > 20, "{seen:?}");
    assert!(open.is_empty(), "integers without a maximum: {open:?}");
    app.shutdown().await;
}
