//! The shape of answers (issue 14, item 6): 405 with `Allow`, a JSON body
//! on 408, names capped and NUL-free, ids only in canonical form, gauges
//! that follow jobs to their end, readiness that needs a writable database,
//! and the documented numeric limits equal to what the validators enforce.

use std::time::Duration;

use serde_json::{Value, json};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use crate::helpers::{pendulum_dataset, spawn_app, spawn_app_with};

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

/// Every numeric limit the schema documents for a dataset is the one the
/// validator enforces: the boundary value passes, one step beyond fails.
#[tokio::test]
async fn documented_limits_match_the_validators() {
    let doc: Value = serde_json::from_str(&pilcod::http::openapi::openapi_json()).unwrap();
    let props = &doc["components"]["schemas"]["CreateDataset"]["properties"];
    let max_name = props["name"]["maxLength"].as_u64().expect("name maxLength") as usize;
    let min_name = props["name"]["minLength"].as_u64().expect("name minLength") as usize;
    let min_d = props["state_dim"]["minimum"]
        .as_f64()
        .expect("state_dim minimum");
    let min_u = props["action_dim"]["minimum"]
        .as_f64()
        .expect("action_dim minimum");
    let dt_excl = props["dt"]["exclusiveMinimum"]
        .as_f64()
        .expect("dt exclusiveMinimum");
    assert_eq!(max_name, pilcod::http::validate::MAX_NAME_CHARS);
    let app = spawn_app().await;
    let post = |patch: Value| {
        let app = &app;
        async move {
            let mut d = json!({"name": "n", "state_dim": 2, "action_dim": 1, "dt": 0.1});
            for (k, v) in patch.as_object().unwrap() {
                d[k] = v.clone();
            }
            app.post("/v1/datasets", &d).await.0
        }
    };
    assert_eq!(post(json!({"name": "n".repeat(max_name)})).await, 201);
    assert_eq!(post(json!({"name": "n".repeat(max_name + 1)})).await, 422);
    assert_eq!(post(json!({"name": "n".repeat(min_name)})).await, 201);
    assert_eq!(post(json!({"name": " ".repeat(min_name)})).await, 422);
    assert_eq!(post(json!({"state_dim": min_d as u64})).await, 201);
    assert_eq!(post(json!({"state_dim": min_d as u64 - 1})).await, 422);
    assert_eq!(post(json!({"action_dim": min_u as u64})).await, 201);
    assert_eq!(post(json!({"dt": dt_excl})).await, 422);
    assert_eq!(post(json!({"dt": dt_excl + 1e-9})).await, 201);
    // Horizons: documented minimum 1 on both endpoints that take one.
    for schema in ["PredictRequest", "OptimizePolicyRequest"] {
        let h = &doc["components"]["schemas"][schema]["properties"]["horizon"];
        assert_eq!(h["minimum"].as_f64(), Some(1.0), "{schema}: {h}");
    }
    app.shutdown().await;
}

/// Every operation documents the error answers it can give.
#[test]
fn every_operation_documents_its_errors() {
    let doc: Value = serde_json::from_str(&pilcod::http::openapi::openapi_json()).unwrap();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            let responses = op["responses"].as_object().unwrap();
            let has = |s: &str| responses.contains_key(s);
            assert!(has("408"), "{method} {path}");
            if path.starts_with("/v1") {
                assert!(has("401"), "{method} {path}");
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
