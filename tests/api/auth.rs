//! Bearer-token auth (issue 14, item 2): with a token configured, every
//! /v1 operation of the router (from the document the router is built
//! with, not a hand list) answers 401 with `WWW-Authenticate` in the one
//! error shape without a valid token, a read-only token only reads, and
//! health stays open; a non-loopback bind without a token is refused.

use pilcod::config::Config;
use pilcod::startup::Application;
use serde_json::Value;

use crate::helpers::spawn_app_with;

const TOKEN: &str = "s3cret-token";
const READER: &str = "read-only-token";

/// Every (method, concrete path) of the router, ids filled with a fresh UUID.
fn operations() -> Vec<(String, String)> {
    let doc: Value = serde_json::from_str(&pilcod::http::openapi::openapi_json()).unwrap();
    let id = uuid::Uuid::now_v7().to_string();
    let mut ops = Vec::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for method in item.as_object().unwrap().keys() {
            let concrete = path
                .replace("{id}", &id)
                .replace("{rollout_id}", &id)
                .replace("{name}", "solved.svg");
            ops.push((method.to_uppercase(), concrete));
        }
    }
    ops
}

#[tokio::test]
async fn every_v1_route_needs_a_token() {
    let app = spawn_app_with(|c| {
        c.api_token = vec![TOKEN.into(), "second".into()];
        c.read_only_token = vec![READER.into()];
    })
    .await;
    let send = |method: &str, path: &str, token: Option<&str>| {
        let mut r = app.client.request(method.parse().unwrap(), app.url(path));
        if let Some(t) = token {
            r = r.bearer_auth(t);
        }
        if method == "POST" {
            r = r.header("content-type", "application/json").body("{}");
        }
        async move { r.send().await.unwrap() }
    };
    let ops = operations();
    let v1: Vec<_> = ops.iter().filter(|(_, p)| p.starts_with("/v1/")).collect();
    assert!(v1.len() >= 30, "{} operations", v1.len());
    for (method, path) in &v1 {
        for token in [None, Some("wrong"), Some("s3cret-toke")] {
            let r = send(method, path, token).await;
            assert_eq!(r.status().as_u16(), 401, "{method} {path} {token:?}");
            let challenge = r.headers()["www-authenticate"]
                .to_str()
                .unwrap()
                .to_string();
            assert!(challenge.starts_with("Bearer"), "{challenge}");
            let body: Value = r.json().await.unwrap();
            assert_eq!(body["error"]["code"], "unauthorized", "{body}");
        }
        for token in [TOKEN, "second"] {
            let s = send(method, path, Some(token)).await.status().as_u16();
            assert!(!matches!(s, 401 | 403 | 405), "{method} {path}: {s}");
        }
        let s = send(method, path, Some(READER)).await.status().as_u16();
        if method == "GET" {
            assert!(!matches!(s, 401 | 403), "{method} {path}: {s}");
        } else {
            assert_eq!(s, 403, "{method} {path}: a read-only token cannot write");
        }
    }
    // Health, readiness, metrics and the documentation stay open by default.
    for path in ["/healthz", "/readyz", "/metrics", "/api/openapi.json"] {
        assert_eq!(
            send("GET", path, None).await.status().as_u16(),
            200,
            "{path}"
        );
    }
    app.shutdown().await;
}

#[tokio::test]
async fn metrics_and_docs_can_need_a_token() {
    let app = spawn_app_with(|c| {
        c.api_token = vec![TOKEN.into()];
        c.metrics_auth = true;
        c.docs_auth = true;
    })
    .await;
    for path in ["/metrics", "/api/openapi.json", "/docs/"] {
        let r = app.client.get(app.url(path)).send().await.unwrap();
        assert_eq!(r.status().as_u16(), 401, "{path}");
        let r = app
            .client
            .get(app.url(path))
            .bearer_auth(TOKEN)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 200, "{path}");
    }
    let r = app.client.get(app.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    app.shutdown().await;
}

#[tokio::test]
async fn a_public_bind_needs_a_token_or_an_explicit_opt_out() {
    let dir = tempfile::tempdir().unwrap();
    let url = format!("sqlite://{}", dir.path().join("a.db").display());
    let public = |tweak: fn(&mut Config)| {
        let mut c = Config::for_database(url.clone());
        c.bind = "0.0.0.0:0".parse().unwrap();
        c.workers = Some(0);
        tweak(&mut c);
        c
    };
    let err = Application::build(public(|_| {}))
        .await
        .err()
        .expect("refused");
    assert!(format!("{err:#}").contains("--api-token"), "{err:#}");
    assert!(
        Application::build(public(|c| c.insecure_no_auth = true))
            .await
            .is_ok()
    );
    assert!(
        Application::build(public(|c| c.api_token = vec![TOKEN.into()]))
            .await
            .is_ok()
    );
}
