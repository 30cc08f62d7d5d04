//! The shape of answers (issue 14, item 6): 405 with `Allow`, a JSON body
//! on 408, names capped and NUL-free, ids only in canonical form, gauges
//! that follow jobs to their end, readiness that needs a writable database,
//! and the documented numeric limits equal to what the validators enforce.

use std::time::Duration;

use serde_json::{Value, json};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use pilcod::config::Config;

use crate::helpers::{TestApp, pendulum_dataset, spawn_app, spawn_app_with};

#[tokio::test]
async fn wrong_method_is_405_with_allow_and_json() {
    let app = spawn_app().await;
    let r = app
        .client
        .put(app.url("/v1/datasets"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 405);
    let allow = r.headers()["allow"].to_str().unwrap().to_string();
    assert!(
        allow.contains("GET") && allow.contains("POST"),
        "Allow: {allow}"
    );
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], "method_not_allowed", "{body}");
    app.shutdown().await;
}

/// Sends raw bytes on a fresh connection and reads the answer until the
/// server closes it or `wait` passes; returns (status, body).
async fn raw_exchange(addr: std::net::SocketAddr, bytes: &[u8], wait: Duration) -> (u16, String) {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(bytes).await.unwrap();
    let mut out = Vec::new();
    let _ = tokio::time::timeout(wait, async {
        let mut buf = [0u8; 4096];
        loop {
            match s.read(&mut buf).await {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    out.extend_from_slice(&buf[..n]);
                    let text = String::from_utf8_lossy(&out);
                    if let Some((head, body)) = text.split_once("\r\n\r\n")
                        && let Some(len) = head.lines().find_map(|l| {
                            l.to_ascii_lowercase()
                                .strip_prefix("content-length: ")
                                .map(|v| v.trim().parse::<usize>().unwrap_or(0))
                        })
                        && body.len() >= len
                    {
                        break;
                    }
                }
            }
        }
    })
    .await;
    let text = String::from_utf8_lossy(&out).to_string();
    let status = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = text
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_string())
        .unwrap_or_default();
    (status, body)
}

/// A body that never finishes arriving is answered 408 in the error shape.
#[tokio::test]
async fn timeout_is_408_with_json_body() {
    let app = spawn_app_with(|c| c.request_timeout_secs = 1).await;
    let head = "POST /v1/datasets HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\ncontent-length: 100\r\n\r\n{\"name\":";
    let (status, body) = raw_exchange(app.addr, head.as_bytes(), Duration::from_secs(10)).await;
    assert_eq!(status, 408, "{body}");
    let v: Value = serde_json::from_str(&body).expect("JSON body");
    assert_eq!(v["error"]["code"], "timeout", "{v}");
    app.shutdown().await;
}

#[tokio::test]
async fn names_are_capped_and_nul_free() {
    let app = spawn_app().await;
    let with = |name: Value, state_names: Value| {
        let mut d = pendulum_dataset();
        d["name"] = name;
        d["state_names"] = state_names;
        d
    };
    let ok_names = json!(["dtheta", "theta"]);
    let (s, b) = app
        .post(
            "/v1/datasets",
            &with(json!("é".repeat(256)), ok_names.clone()),
        )
        .await;
    assert_eq!(s, 201, "{b}");
    for (name, names, field) in [
        (json!("x".repeat(257)), ok_names.clone(), "name"),
        (json!("a\u{0}b"), ok_names.clone(), "name"),
        (json!("ok"), json!(["a\u{0}", "b"]), "state_names[0]"),
        (json!("ok"), json!(["a", "y".repeat(257)]), "state_names[1]"),
    ] {
        let (s, b) = app.post("/v1/datasets", &with(name, names)).await;
        assert_eq!(s, 422, "{b}");
        let msg = b["error"]["message"].as_str().unwrap();
        assert!(msg.starts_with(field), "{msg}");
    }
    app.shutdown().await;
}

#[tokio::test]
async fn ids_only_in_canonical_form() {
    let app = spawn_app().await;
    let id = app.create_dataset().await;
    assert_eq!(app.get(&format!("/v1/datasets/{id}")).await.0, 200);
    let simple = id.replace('-', "");
    for other in [
        format!("{{{id}}}"),
        format!("urn:uuid:{id}"),
        simple.clone(),
    ] {
        let (s, b) = app.get(&format!("/v1/datasets/{other}")).await;
        assert_eq!(s, 404, "{other}: {b}");
    }
    // In bodies too: a braced or unhyphenated dataset_id is refused, naming the field.
    for other in [format!("{{{id}}}"), simple] {
        let (s, b) = app
            .post(
                "/v1/models",
                &json!({"dataset_id": other, "method": "standard"}),
            )
            .await;
        assert_eq!(s, 422, "{b}");
        assert!(
            b["error"]["message"]
                .as_str()
                .unwrap()
                .contains("dataset_id"),
            "{b}"
        );
    }
    app.shutdown().await;
}

fn gauge(text: &str, kind: &str, status: &str) -> Option<f64> {
    let key = format!("pilcod_jobs_by_kind{{kind=\"{kind}\",status=\"{status}\"}}");
    text.lines()
        .find_map(|l| l.strip_prefix(&key))
        .and_then(|v| v.trim().parse().ok())
}

/// The per-kind gauges go back to 0 once the jobs they counted have ended.
#[tokio::test]
async fn job_gauges_reset_when_jobs_end() {
    let app = spawn_app_with(|c| c.workers = Some(0)).await;
    let id = app
        .store
        .enqueue_job("train_model", &json!({}), 1)
        .await
        .unwrap();
    let claimed = app
        .store
        .claim_next_job("test-worker", 60_000)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(claimed.id, id);
    let metrics = || async {
        let r = app.client.get(app.url("/metrics")).send().await.unwrap();
        r.text().await.unwrap()
    };
    let text = metrics().await;
    assert_eq!(gauge(&text, "train_model", "running"), Some(1.0), "{text}");
    assert!(
        app.store
            .finish_job(
                id,
                "test-worker",
                pilcod::store::jobs::JobStatus::Failed,
                Some("x")
            )
            .await
            .unwrap()
    );
    let text = metrics().await;
    assert_eq!(gauge(&text, "train_model", "running"), Some(0.0), "{text}");
    assert_eq!(gauge(&text, "train_model", "failed"), Some(1.0), "{text}");
    app.shutdown().await;
}

/// A server on a database it can read but not write is not ready.
#[tokio::test]
async fn readiness_needs_a_writable_database() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("pilcod.db");
    let url = format!("sqlite://{}", path.display());
    {
        let rw = pilcod::store::Store::connect(&url).await.unwrap();
        assert!(rw.writable().await);
        rw.close().await;
    }
    let ro = pilcod::store::Store::connect(&format!("{url}?mode=ro"))
        .await
        .unwrap();
    assert!(ro.ping().await, "the read-only database answers reads");
    assert!(!ro.writable().await, "but takes no write");
    ro.close().await;
    let app = spawn_app_with(|c| c.database_url = format!("{url}?mode=ro")).await;
    let (s, b) = app.get("/readyz").await;
    assert_eq!(s, 503, "{b}");
    assert!(
        b["error"]["message"].as_str().unwrap().contains("writable"),
        "{b}"
    );
    app.shutdown().await;
}

/// The config of [`documented_limits_match_the_validators`]'s server:
/// small `--max-*` limits, so the boundary of each is cheap to reach.
fn small_limits(c: &mut Config) {
    c.workers = Some(0);
    c.max_horizon = 6;
    c.max_iterations = 4;
    c.max_training_points = 1200;
    c.max_dim = 8;
    c.max_upload_transitions = 20;
}

/// A standard model imported with fixed hyperparameters on the pendulum
/// dataset (ready at once, no worker needed); returns (dataset, model).
async fn imported_model(app: &TestApp) -> (String, String) {
    let ds = app.create_dataset().await;
    let (s, b) = app
        .post(
            &format!("/v1/datasets/{ds}/rollouts"),
            &crate::helpers::trajectory(20, 1),
        )
        .await;
    assert_eq!(s, 201, "{b}");
    let m = app.import_standard_model(&ds).await;
    (ds, m["id"].as_str().unwrap().to_string())
}

/// `base` with `patch`'s fields set (one level deep: objects merge).
fn merged(mut base: Value, patch: Value) -> Value {
    for (k, v) in patch.as_object().unwrap() {
        match (base.get_mut(k), v) {
            (Some(Value::Object(b)), Value::Object(p)) => {
                for (pk, pv) in p {
                    b.insert(pk.clone(), pv.clone());
                }
            }
            _ => base[k] = v.clone(),
        }
    }
    base
}

/// Every numeric limit the OpenAPI document states is the one the
/// validators enforce. The limits come from one table
/// (`pilcod::http::bounds::documented`, which the validators' constants
/// feed and `openapi::api_doc_for` writes into the document); this reads
/// them back from the document a server with small `--max-*` limits
/// serves, checks each equals the table's, and probes each against that
/// server: the boundary value is accepted, one step beyond is a 422
/// naming the field. A limit in the table without a probe here fails.
#[tokio::test]
async fn documented_limits_match_the_validators() {
    use pilcod::http::bounds::{Keyword, Target};
    let app = spawn_app_with(small_limits).await;
    let mut config = Config::for_database("sqlite://unused.db");
    small_limits(&mut config);
    let (_, doc) = app.get("/api/openapi.json").await;
    let (ds, model) = imported_model(&app).await;
    let gaussian = json!({"mean": [0.0, 0.0], "cov": [[0.01, 0.0], [0.0, 0.01]]});
    let optimize = json!({"model_id": model, "policy": {"type": "rbf", "centres": 2},
                          "cost": {"type": "pendulum"}, "initial": gaussian, "horizon": 3});
    let train = json!({"dataset_id": ds, "method": "standard"});
    let experiment =
        json!({"system": "pendulum", "method": "standard", "iterations": 1, "horizon": 3});
    let study = json!({"system": "pendulum", "methods": ["integral"], "seeds": 1,
                       "iterations": 1, "horizon": 3});
    let dataset = json!({"name": "n", "state_dim": 2, "action_dim": 1, "dt": 0.1});
    let list_paths: Vec<String> = doc["paths"]
        .as_object()
        .unwrap()
        .iter()
        .filter(|(_, item)| {
            item["get"]["parameters"]
                .as_array()
                .is_some_and(|ps| ps.iter().any(|p| p["name"] == "limit"))
        })
        .map(|(path, _)| path.clone())
        .collect();
    assert!(list_paths.len() >= 6, "{list_paths:?}");
    let limits = pilcod::http::bounds::documented(&config);
    for l in &limits {
        // What the document says: the schema that carries the limit.
        let carrier = match l.target {
            Target::Property {
                schema,
                property,
                items,
            } => {
                // Under `allOf/0` where a cross-field rule wraps the derived schema.
                let mut p = pilcod::http::openapi::property_pointer(&doc, schema, property);
                if items {
                    p.push_str("/items");
                }
                doc.pointer(&p)
            }
            Target::Schema { pointer } => doc.pointer(&format!("/components/schemas/{pointer}")),
            Target::Query { name } => {
                let item = &doc["paths"][&list_paths[0]]["get"];
                item["parameters"]
                    .as_array()
                    .and_then(|ps| ps.iter().find(|p| p["name"] == name))
                    .map(|p| &p["schema"])
            }
        };
        assert_eq!(
            carrier.and_then(|s| s[l.keyword.name()].as_f64()),
            Some(l.value),
            "{l:?}: the served document states another value"
        );
        // A real number (not a count) has values below a minimum of 0.
        let real = carrier.is_some_and(|s| {
            s["type"] == "number"
                || s["type"]
                    .as_array()
                    .is_some_and(|t| t.contains(&json!("number")))
        });
        // Requests carrying a value: (method, path, body or none, field named on refusal).
        let v = l.value;
        let (ok, bad): (f64, Option<f64>) = match l.keyword {
            Keyword::Minimum | Keyword::MinLength | Keyword::MinItems => {
                (v, (real || v >= 1.0).then_some(v - 1.0))
            }
            Keyword::Maximum | Keyword::MaxLength | Keyword::MaxItems => (v, Some(v + 1.0)),
            Keyword::ExclusiveMinimum => (v + 1e-6, Some(v)),
        };
        if let Target::Query { name } = l.target {
            for path in &list_paths {
                let path = path.replace("{id}", &ds);
                let (s, b) = app.get(&format!("{path}?{name}={ok}")).await;
                assert_eq!(s, 200, "{path} {name}={ok}: {b}");
                if let Some(bad) = bad {
                    let (s, b) = app.get(&format!("{path}?{name}={bad}")).await;
                    assert_eq!(s, 400, "{path} {name}={bad}: {b}");
                    assert!(
                        b["error"]["message"].as_str().unwrap().contains(name),
                        "{b}"
                    );
                }
            }
            continue;
        }
        // (component or pointer, the field the refusal names)
        let (schema, property) = match l.target {
            Target::Property {
                schema, property, ..
            } => (schema, property),
            Target::Schema { pointer } => (pointer, schema_field(pointer)),
            Target::Query { .. } => unreachable!(),
        };
        let int = |x: f64| json!(x as u64);
        let hyp =
            json!({"lengthscales": [1.0, 1.0, 1.0, 1.0], "signal_std": 1.0, "noise_std": 0.01});
        let import =
            |h: Value| json!({"dataset_id": ds, "method": "standard", "hyperparameters": [h, hyp]});
        // A Σ_κ on an integral model of the pendulum dataset (one
        // reconstructed state, so a list takes one value).
        let kappa = |k: Value| json!({"dataset_id": ds, "method": "integral", "sigma_kappa": k});
        let cost = |c: Value| merged(optimize.clone(), json!({"cost": c}));
        let saturating = json!({"type": "saturating", "target": [0.0, 0.0], "width": 1.0});
        let pole_tip = json!({"type": "pole_tip", "target": [0.0, 0.0], "width": 1.0, "angle": 1, "length": 1.0});
        let body = |x: f64| -> (String, Value) {
            let p = property;
            match schema {
                "HyperparametersDto" => {
                    let value = if p == "lengthscales" {
                        json!([x, 1.0, 1.0, 1.0])
                    } else {
                        json!(x)
                    };
                    (
                        "/v1/models".into(),
                        import(merged(hyp.clone(), json!({ p: value }))),
                    )
                }
                "ActionBoundDto/oneOf/0" => (
                    "/v1/datasets".into(),
                    merged(dataset.clone(), json!({"action_bounds": [x]})),
                ),
                "CostDto/oneOf/0/properties/width" => (
                    "/v1/policies/optimize".into(),
                    cost(merged(saturating.clone(), json!({"width": x}))),
                ),
                "CostWeightsDto/oneOf/0/items" => (
                    "/v1/policies/optimize".into(),
                    cost(merged(saturating.clone(), json!({"weights": [x, 1.0]}))),
                ),
                "CostDto/oneOf/1/properties/width" | "CostDto/oneOf/1/properties/length" => (
                    "/v1/policies/optimize".into(),
                    cost(merged(
                        pole_tip.clone(),
                        json!({ schema.rsplit('/').next().unwrap(): x }),
                    )),
                ),
                "OneOrMany/oneOf/0" => ("/v1/models".into(), kappa(json!({"variance": x}))),
                "OneOrMany/oneOf/1/items" => ("/v1/models".into(), kappa(json!({"variance": [x]}))),
                "OneOrMany/oneOf/1" => (
                    "/v1/models".into(),
                    kappa(json!({"variance": vec![0.1; x as usize]})),
                ),
                "SigmaKappaDto/oneOf/2/properties/factor" => {
                    ("/v1/models".into(), kappa(json!({"factor": x})))
                }
                "SigmaKappaDto/oneOf/3" => ("/v1/models".into(), kappa(json!(x))),
                "SigmaKappaDto/oneOf/4/anyOf/0/properties/fixed_std/items" => {
                    ("/v1/models".into(), kappa(json!({"fixed_std": [x]})))
                }
                "SigmaKappaDto/oneOf/4/anyOf/0/properties/fixed_std" => (
                    "/v1/models".into(),
                    kappa(json!({"fixed_std": vec![0.1; x as usize]})),
                ),
                "SigmaKappaDto/oneOf/4/anyOf/1/properties/inflate" => {
                    ("/v1/models".into(), kappa(json!({"inflate": x})))
                }
                "CreateDataset" => {
                    let value = match (p, l.keyword) {
                        ("name", _) => json!("n".repeat(x as usize)),
                        ("state_names", _) => json!(["a", "b".repeat(x as usize)]),
                        ("dt", _) => json!(x),
                        _ => int(x),
                    };
                    let base = if p == "state_names" {
                        merged(dataset.clone(), json!({"state_names": ["a", "b"]}))
                    } else {
                        dataset.clone()
                    };
                    ("/v1/datasets".into(), merged(base, json!({ p: value })))
                }
                "CreateRollout" => {
                    let n = x as usize;
                    let max = config.max_upload_transitions;
                    let rows = |k: usize, row: Value| json!(vec![row; k]);
                    let value = match p {
                        // T = states − 1 actions (at most the limit: a refusal
                        // beyond it then names states).
                        "states" => json!({"states": rows(n, json!([0.0, 0.0])),
                                           "actions": rows(n.saturating_sub(1).min(max), json!([0.0]))}),
                        // Two states at least: a refusal below one action
                        // then names actions.
                        "actions" => json!({"states": rows((n + 1).max(2), json!([0.0, 0.0])),
                                            "actions": rows(n, json!([0.0]))}),
                        _ => json!({"transitions": rows(n, json!({"state": [0.0, 0.0],
                                     "action": [0.0], "next_state": [0.0, 0.0]}))}),
                    };
                    (format!("/v1/datasets/{ds}/rollouts"), value)
                }
                "PredictRequest" => (
                    format!("/v1/models/{model}/predict"),
                    json!({"initial": gaussian, "horizon": x as u64,
                           "actions": vec![[0.0]; x as usize]}),
                ),
                "OptimizePolicyRequest" => (
                    "/v1/policies/optimize".into(),
                    merged(optimize.clone(), json!({ p: int(x) })),
                ),
                "BudgetDto" => (
                    "/v1/policies/optimize".into(),
                    merged(optimize.clone(), json!({"budget": { p: int(x) }})),
                ),
                "PolicySpecDto" => (
                    "/v1/policies/optimize".into(),
                    merged(optimize.clone(), json!({"policy": { p: int(x) }})),
                ),
                "TrainingDto" => (
                    "/v1/models".into(),
                    merged(train.clone(), json!({"training": { p: int(x) }})),
                ),
                "SparseDto" => (
                    "/v1/models".into(),
                    merged(
                        train.clone(),
                        json!({"sparse": merged(json!({"inducing": 1, "subset": 1200}), json!({ p: int(x) }))}),
                    ),
                ),
                "LoopBudgetDto" => (
                    "/v1/experiments".into(),
                    merged(experiment.clone(), json!({"policy_budget": { p: int(x) }})),
                ),
                "CreateExperiment" => (
                    "/v1/experiments".into(),
                    merged(experiment.clone(), json!({ p: int(x) })),
                ),
                "EvaluationDto/oneOf/1/properties/particles" => (
                    "/v1/experiments".into(),
                    merged(
                        experiment.clone(),
                        json!({"evaluation": {"kind": "particles", "particles": int(x)}}),
                    ),
                ),
                "CreateStudy" => {
                    let value = match p {
                        "sigma_kappa" => json!(
                            (0..x as usize)
                                .map(|k| json!({"factor": k + 1}))
                                .collect::<Vec<_>>()
                        ),
                        "relations" => json!(vec!["trapezoid"; x as usize]),
                        "methods" => json!(vec!["integral"; x as usize]),
                        _ => int(x),
                    };
                    (
                        "/v1/studies".into(),
                        merged(study.clone(), json!({ p: value })),
                    )
                }
                other => panic!("{l:?}: no probe for schema {other}; add one"),
            }
        };
        let (path, b) = body(ok);
        let (s, r) = app.post(&path, &b).await;
        assert!(
            (200..300).contains(&s),
            "{l:?}: the boundary value {ok} is refused ({s}): {r}"
        );
        if let Some(bad) = bad {
            let (path, b) = body(bad);
            let (s, r) = app.post(&path, &b).await;
            assert_eq!(
                s, 422,
                "{l:?}: {bad} beyond the boundary is not refused: {r}"
            );
            let msg = r["error"]["message"].as_str().unwrap();
            assert!(msg.contains(property), "{l:?}: {msg}");
        }
    }
    app.shutdown().await;
}

/// Σ_κ is one shape on the three routes (issue 12), and the document says
/// exactly what each takes: a model's lists hold one value per
/// reconstructed state (`SigmaKappaDto`, any length ≥ 1), a learning
/// loop's one value for every state (`LoopSigmaKappaDto`, the same shape
/// with its lists capped at one item). Checked on the served document and
/// against the server: a list of one is taken by every route, a list of two
/// by a model with two reconstructed states only.
#[tokio::test]
async fn sigma_kappa_lists_are_documented_per_route() {
    let app = spawn_app_with(|c| c.workers = Some(0)).await;
    let (_, doc) = app.get("/api/openapi.json").await;
    let schemas = &doc["components"]["schemas"];
    let refs = |pointer: &str| doc.pointer(pointer).cloned().unwrap_or(Value::Null);
    assert_eq!(
        refs("/components/schemas/CreateModel/allOf/0/properties/sigma_kappa/oneOf/0/$ref"),
        "#/components/schemas/SigmaKappaDto"
    );
    assert_eq!(
        refs("/components/schemas/CreateExperiment/properties/sigma_kappa/oneOf/0/$ref"),
        "#/components/schemas/LoopSigmaKappaDto"
    );
    assert_eq!(
        refs("/components/schemas/CreateStudy/properties/sigma_kappa/items/$ref"),
        "#/components/schemas/LoopSigmaKappaDto"
    );
    // The loop's shape is the model's, its two lists capped at one item.
    let mut model = schemas["SigmaKappaDto"].clone();
    let mut looped = schemas["LoopSigmaKappaDto"].clone();
    assert_eq!(
        looped.pointer("/oneOf/1/properties/variance/oneOf/1/maxItems"),
        Some(&json!(1))
    );
    assert_eq!(
        looped.pointer("/oneOf/4/anyOf/0/properties/fixed_std/maxItems"),
        Some(&json!(1))
    );
    model["oneOf"][1]["properties"]["variance"] = schemas["OneOrMany"].clone();
    for s in [&mut model, &mut looped] {
        let variance = &mut s["oneOf"][1]["properties"]["variance"];
        variance["oneOf"][1]
            .as_object_mut()
            .unwrap()
            .remove("maxItems");
        for p in ["/oneOf/1", "/oneOf/1/properties/variance", ""] {
            s.pointer_mut(p)
                .unwrap()
                .as_object_mut()
                .unwrap()
                .remove("description");
        }
        s["oneOf"][4]["anyOf"][0]["properties"]["fixed_std"]
            .as_object_mut()
            .unwrap()
            .remove("maxItems");
    }
    assert_eq!(
        model, looped,
        "the loop's Σ_κ differs beyond its lists' length"
    );

    let loops = [
        (
            "/v1/experiments",
            json!({"system": "pendulum", "method": "integral", "iterations": 1, "horizon": 3}),
            "sigma_kappa",
        ),
        (
            "/v1/studies",
            json!({"system": "pendulum", "methods": ["integral"], "seeds": 1, "iterations": 1,
                   "horizon": 3}),
            "sigma_kappa[0]",
        ),
    ];
    for (list, n, ok) in [
        (json!({"variance": [1e-6]}), 1, true),
        (json!({"fixed_std": [1e-3]}), 1, true),
        (json!({"variance": [1e-6, 1e-4]}), 2, false),
        (json!({"fixed_std": [1e-3, 1e-2]}), 2, false),
    ] {
        for (path, base, field) in &loops {
            let sigma = if *path == "/v1/studies" {
                json!([list.clone()])
            } else {
                list.clone()
            };
            let (s, b) = app
                .post(path, &merged(base.clone(), json!({"sigma_kappa": sigma})))
                .await;
            if ok {
                assert_eq!(s, 202, "{path} {list}: {b}");
            } else {
                assert_eq!(s, 422, "{path} {list}: {b}");
                let msg = b["error"]["message"].as_str().unwrap();
                assert!(
                    msg.starts_with(field) && msg.contains(&format!("gives {n} values")),
                    "{msg}"
                );
            }
        }
    }
    // A model with two reconstructed states takes a list of two.
    let (s, ds) = app
        .post(
            "/v1/datasets",
            &json!({"name": "two pairs", "state_dim": 4, "action_dim": 1, "dt": 0.1,
                    "position_velocity_pairs": [[0, 1], [2, 3]]}),
        )
        .await;
    assert_eq!(s, 201, "{ds}");
    let ds = ds["id"].as_str().unwrap();
    let (s, b) = app
        .post(
            &format!("/v1/datasets/{ds}/rollouts"),
            &json!({"states": [[0.0, 0.0, 0.0, 0.0], [0.1, 0.1, 0.1, 0.1], [0.2, 0.1, 0.2, 0.1]],
                    "actions": [[0.0], [0.1]]}),
        )
        .await;
    assert_eq!(s, 201, "{b}");
    for list in [
        json!({"variance": [1e-6, 1e-4]}),
        json!({"fixed_std": [1e-3, 1e-2]}),
    ] {
        let (s, b) = app
            .post(
                "/v1/models",
                &json!({"dataset_id": ds, "method": "integral", "sigma_kappa": list}),
            )
            .await;
        assert_eq!(s, 202, "{list}: {b}");
    }
    app.shutdown().await;
}

/// The field a refusal of the limit at `pointer` (a
/// `bounds::Target::Schema`) names.
fn schema_field(pointer: &str) -> &'static str {
    match pointer {
        "ActionBoundDto/oneOf/0" => "action_bounds",
        p if p.ends_with("/width") => "cost.width",
        p if p.ends_with("/length") => "cost.length",
        p if p.starts_with("CostWeightsDto/") => "weights",
        p if p.starts_with("OneOrMany/") || p.starts_with("SigmaKappaDto/") => "sigma_kappa",
        p if p.starts_with("EvaluationDto/") => "evaluation.particles",
        other => panic!("{other}: no probe for this schema; add one"),
    }
}

/// Every operation documents the error answers it can give: 405 with
/// `Allow` (the path's methods), 408 and 503 with `Retry-After` (the
/// connection cap) everywhere; 401 on `/v1` and 403 on its writes; 400,
/// 413, 415, 422 with a body; 404 with a path id.
#[test]
fn every_operation_documents_its_errors() {
    let doc: Value = serde_json::from_str(&pilcod::http::openapi::openapi_json()).unwrap();
    for (path, item) in doc["paths"].as_object().unwrap() {
        let mut allow: Vec<String> = item
            .as_object()
            .unwrap()
            .keys()
            .map(|m| m.to_uppercase())
            .collect();
        if allow.iter().any(|m| m == "GET") {
            allow.push("HEAD".into());
        }
        for (method, op) in item.as_object().unwrap() {
            let responses = op["responses"].as_object().unwrap();
            let has = |s: &str| responses.contains_key(s);
            for s in ["405", "408", "503"] {
                assert!(has(s), "{method} {path}: {s}");
                assert_eq!(
                    responses[s]["content"]["application/json"]["schema"]["$ref"],
                    "#/components/schemas/ErrorBody",
                    "{method} {path}: {s}"
                );
            }
            let documented: Vec<String> =
                responses["405"]["headers"]["Allow"]["schema"]["examples"][0]
                    .as_str()
                    .expect("an Allow example")
                    .split(", ")
                    .map(String::from)
                    .collect();
            let mut a = allow.clone();
            a.sort();
            let mut d = documented.clone();
            d.sort();
            assert_eq!(a, d, "{method} {path}: Allow");
            assert!(
                responses["503"]["headers"].get("Retry-After").is_some() || path == "/readyz",
                "{method} {path}: 503 without Retry-After"
            );
            if path.starts_with("/v1") || path == "/metrics" {
                assert!(has("401"), "{method} {path}");
            }
            if path.starts_with("/v1") && method != "get" {
                assert!(has("403"), "{method} {path}");
            }
            if op.get("requestBody").is_some() {
                for s in ["400", "413", "415", "422"] {
                    assert!(has(s), "{method} {path}: {s}");
                }
            }
            if path.contains('{') {
                assert!(has("404"), "{method} {path}");
            }
        }
    }
}

/// Every path answers each method it does not take with 405 in the error
/// shape and an `Allow` header listing exactly what the document says it
/// takes (generated from the document, so a new route is covered).
#[tokio::test]
async fn every_path_answers_other_methods_with_405_and_allow() {
    let app = spawn_app_with(|c| c.workers = Some(0)).await;
    let doc: Value = serde_json::from_str(&pilcod::http::openapi::openapi_json()).unwrap();
    let id = uuid::Uuid::now_v7().to_string();
    let mut checked = 0;
    for (path, item) in doc["paths"].as_object().unwrap() {
        let concrete = path
            .split('/')
            .map(|seg| match seg {
                "{name}" => "cost_to_go.svg",
                s if s.starts_with('{') => id.as_str(),
                s => s,
            })
            .collect::<Vec<_>>()
            .join("/");
        let takes: Vec<String> = item
            .as_object()
            .unwrap()
            .keys()
            .map(|m| m.to_uppercase())
            .collect();
        let (_, first) = item.as_object().unwrap().iter().next().unwrap();
        let documented = first["responses"]["405"]["headers"]["Allow"]["schema"]["examples"][0]
            .as_str()
            .unwrap()
            .to_string();
        let mut want: Vec<&str> = documented.split(", ").collect();
        want.sort();
        for method in ["GET", "POST", "PUT", "DELETE", "PATCH"] {
            if takes.iter().any(|m| m == method) {
                continue;
            }
            let r = app
                .client
                .request(method.parse().unwrap(), app.url(&concrete))
                .send()
                .await
                .unwrap();
            assert_eq!(r.status().as_u16(), 405, "{method} {concrete}");
            let allow = r.headers()["allow"].to_str().unwrap().to_string();
            let mut got: Vec<&str> = allow.split(',').map(str::trim).collect();
            got.sort();
            assert_eq!(got, want, "{method} {concrete}: Allow {allow}");
            let body: Value = r.json().await.unwrap();
            assert_eq!(body["error"]["code"], "method_not_allowed", "{body}");
            checked += 1;
        }
    }
    assert!(checked > 50, "{checked}");
    app.shutdown().await;
}

/// Each kind of error a client can cause comes as `{"error": {"code",
/// "message"}}` with a JSON content type: 400, 401 (with
/// `WWW-Authenticate`), 403, 404 (an unknown route and an unknown id), 405,
/// 409, 413, 415 and 422 (408 and 503 have their own tests here and in
/// `hostile.rs`).
#[tokio::test]
async fn every_error_has_the_json_shape() {
    async fn check(r: reqwest::Response, status: u16, code: &str) {
        assert_eq!(r.status().as_u16(), status, "{code}");
        let ct = r.headers()["content-type"].to_str().unwrap().to_string();
        assert!(ct.starts_with("application/json"), "{code}: {ct}");
        let body: Value = r.json().await.unwrap();
        assert_eq!(body["error"]["code"], code, "{body}");
        assert!(
            !body["error"]["message"].as_str().unwrap().is_empty(),
            "{body}"
        );
    }
    let app = spawn_app_with(|c| {
        c.workers = Some(0);
        c.max_body_bytes = 1000;
    })
    .await;
    let c = &app.client;
    let ds = app.create_dataset().await;
    let post = |path: &str| {
        c.post(app.url(path))
            .header("content-type", "application/json")
    };
    check(
        post("/v1/datasets").body("{").send().await.unwrap(),
        400,
        "malformed_json",
    )
    .await;
    check(
        app.client
            .get(app.url("/v1/jobs?limit=x"))
            .send()
            .await
            .unwrap(),
        400,
        "invalid_query",
    )
    .await;
    check(
        app.client.get(app.url("/nowhere")).send().await.unwrap(),
        404,
        "not_found",
    )
    .await;
    let missing = uuid::Uuid::now_v7();
    check(
        app.client
            .get(app.url(&format!("/v1/models/{missing}")))
            .send()
            .await
            .unwrap(),
        404,
        "not_found",
    )
    .await;
    check(
        app.client.patch(app.url("/v1/jobs")).send().await.unwrap(),
        405,
        "method_not_allowed",
    )
    .await;
    check(
        post("/v1/datasets")
            .body("x".repeat(2000))
            .send()
            .await
            .unwrap(),
        413,
        "payload_too_large",
    )
    .await;
    check(
        c.post(app.url("/v1/datasets"))
            .header("content-type", "text/plain")
            .body("{}")
            .send()
            .await
            .unwrap(),
        415,
        "unsupported_media_type",
    )
    .await;
    check(
        post("/v1/datasets")
            .body(r#"{"name": "x"}"#)
            .send()
            .await
            .unwrap(),
        422,
        "invalid_field",
    )
    .await;
    // A dataset a queued job uses cannot be deleted.
    let (s, b) = app
        .post(
            &format!("/v1/datasets/{ds}/rollouts"),
            &crate::helpers::trajectory(5, 1),
        )
        .await;
    assert_eq!(s, 201, "{b}");
    let (s, b) = app
        .post(
            "/v1/models",
            &json!({"dataset_id": ds, "method": "standard"}),
        )
        .await;
    assert_eq!(s, 202, "{b}");
    check(
        c.delete(app.url(&format!("/v1/datasets/{ds}")))
            .send()
            .await
            .unwrap(),
        409,
        "conflict",
    )
    .await;
    app.shutdown().await;

    let app = spawn_app_with(|c| {
        c.workers = Some(0);
        c.api_token = vec!["full-token".into()];
        c.read_only_token = vec!["read-token".into()];
    })
    .await;
    let r = app
        .client
        .get(app.url("/v1/datasets"))
        .send()
        .await
        .unwrap();
    assert!(r.headers().contains_key("www-authenticate"));
    check(r, 401, "unauthorized").await;
    let r = app
        .client
        .post(app.url("/v1/datasets"))
        .bearer_auth("read-token")
        .json(&pendulum_dataset())
        .send()
        .await
        .unwrap();
    check(r, 403, "forbidden").await;
    app.shutdown().await;
}

/// A cost's state indices are checked against the dataset's angle
/// states (issue 14): `pendulum` and `pole_tip` need an angle state,
/// `saturating`'s `angles` must be angle states listed once, a pole tip's
/// `base` must not be one.
#[tokio::test]
async fn costs_check_state_indices_against_angle_states() {
    let app = spawn_app_with(|c| c.workers = Some(0)).await;
    let (_, model) = imported_model(&app).await;
    let optimize = |cost: Value| {
        json!({"model_id": model, "policy": {"type": "rbf", "centres": 2}, "cost": cost,
               "initial": {"mean": [0.0, 0.0], "cov": [[0.01, 0.0], [0.0, 0.01]]}, "horizon": 3})
    };
    // The pendulum dataset: state 0 (dθ) is not an angle, state 1 (θ) is.
    for (cost, field) in [
        (json!({"type": "pendulum", "angle": 0}), "cost.angle"),
        (json!({"type": "pendulum", "angle": 2}), "cost.angle"),
        (
            json!({"type": "saturating", "target": [0.0, 3.1], "width": 0.5, "angles": [0]}),
            "cost.angles[0]",
        ),
        (
            json!({"type": "saturating", "target": [0.0, 3.1], "width": 0.5, "angles": [1, 1]}),
            "cost.angles[1]",
        ),
        (
            json!({"type": "pole_tip", "target": [0.0, 0.0], "width": 0.25, "angle": 0, "length": 0.6}),
            "cost.angle",
        ),
        (
            json!({"type": "pole_tip", "target": [0.0, 0.0], "width": 0.25, "angle": 1, "base": 1, "length": 0.6}),
            "cost.base",
        ),
    ] {
        let (s, b) = app
            .post("/v1/policies/optimize", &optimize(cost.clone()))
            .await;
        assert_eq!(s, 422, "{cost}: {b}");
        let msg = b["error"]["message"].as_str().unwrap();
        assert!(msg.starts_with(field), "{cost}: {msg}");
    }
    for cost in [
        json!({"type": "pendulum", "angle": 1}),
        json!({"type": "pendulum"}),
        json!({"type": "saturating", "target": [0.0, 3.1], "width": 0.5, "angles": [1]}),
        json!({"type": "pole_tip", "target": [0.0, 0.0], "width": 0.25, "angle": 1, "base": 0, "length": 0.6}),
    ] {
        let (s, b) = app
            .post("/v1/policies/optimize", &optimize(cost.clone()))
            .await;
        assert_eq!(s, 202, "{cost}: {b}");
    }
    app.shutdown().await;
}
