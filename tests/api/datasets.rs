//! Datasets and rollouts over HTTP: stored whole, read back exactly.

use serde_json::json;

use crate::helpers::{spawn_app, trajectory};

#[tokio::test]
async fn dataset_create_list_get() {
    let app = spawn_app().await;
    let id = app.create_dataset().await;
    let (s, ds) = app.get(&format!("/v1/datasets/{id}")).await;
    assert_eq!(s, 200);
    assert_eq!(ds["state_dim"], 2);
    assert_eq!(ds["angle_states"], json!([1]));
    assert_eq!(ds["position_velocity_pairs"], json!([[1, 0]]));
    assert_eq!(ds["n_rollouts"], 0);
    let (s, list) = app.get("/v1/datasets").await;
    assert_eq!(s, 200);
    assert_eq!(list["items"].as_array().map(Vec::len), Some(1));
    assert_eq!(list["items"][0]["id"], id.as_str());
    app.shutdown().await;
}

#[tokio::test]
async fn rollouts_round_trip_exactly() {
    let app = spawn_app().await;
    let id = app.create_dataset().await;
    let traj = trajectory(50, 1);
    let (s, r) = app
        .post(&format!("/v1/datasets/{id}/rollouts"), &traj)
        .await;
    assert_eq!(s, 201, "{r}");
    assert_eq!(r["kind"], "trajectory");
    assert_eq!(r["n_transitions"], 50);
    let rid = r["id"].as_str().unwrap().to_string();

    let batch = json!({"transitions": [
        {"state": [0.1, 0.2], "action": [1.0], "next_state": [0.15, 0.21]},
        {"state": [-0.1, 3.0], "action": [-2.5], "next_state": [-0.2, 2.99]},
    ]});
    let (s, b) = app
        .post(&format!("/v1/datasets/{id}/rollouts"), &batch)
        .await;
    assert_eq!(s, 201, "{b}");
    assert_eq!(b["kind"], "transitions");
    assert_eq!(b["n_transitions"], 2);

    let (s, list) = app.get(&format!("/v1/datasets/{id}/rollouts")).await;
    assert_eq!(s, 200);
    assert_eq!(list["items"].as_array().map(Vec::len), Some(2));
    let (_, ds) = app.get(&format!("/v1/datasets/{id}")).await;
    assert_eq!(ds["n_transitions"], 52);
    assert_eq!(ds["n_rollouts"], 2);

    // f64 values survive storage bit for bit.
    let (s, full) = app.get(&format!("/v1/datasets/{id}/rollouts/{rid}")).await;
    assert_eq!(s, 200);
    assert_eq!(full["states"], traj["states"]);
    assert_eq!(full["actions"], traj["actions"]);

    // The store hands the core the transitions (x_t, u_t, x_{t+1}).
    let t = app
        .store
        .load_transitions(uuid::Uuid::parse_str(&id).unwrap(), None)
        .await
        .unwrap();
    assert_eq!(t.len(), 52);
    assert_eq!(t.states[(1, 0)], traj["states"][1][0].as_f64().unwrap());
    assert_eq!(
        t.next_states[(0, 1)],
        traj["states"][1][1].as_f64().unwrap()
    );
    assert_eq!(t.states[(51, 1)], 3.0);
    app.shutdown().await;
}

/// Bodies of tens of MB are accepted (the body limit is set deliberately).
#[tokio::test]
async fn large_upload_is_accepted() {
    let app = spawn_app().await;
    let id = app.create_dataset().await;
    let traj = trajectory(200_000, 2);
    let body = serde_json::to_vec(&traj).unwrap();
    assert!(body.len() > 10_000_000, "{} bytes", body.len());
    let (s, r) = app
        .post_raw(&format!("/v1/datasets/{id}/rollouts"), body)
        .await;
    assert_eq!(s, 201, "{r}");
    assert_eq!(r["n_transitions"], 200_000);
    app.shutdown().await;
}

#[tokio::test]
async fn health_ready_metrics_docs() {
    let app = spawn_app().await;
    assert_eq!(app.get("/healthz").await.0, 200);
    assert_eq!(app.get("/readyz").await.0, 200);
    app.create_dataset().await;
    let r = app.client.get(app.url("/metrics")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let text = r.text().await.unwrap();
    assert!(text.contains("pilcod_http_requests_total"), "{text}");
    assert!(text.contains("pilcod_jobs"), "{text}");
    let r = app.client.get(app.url("/docs/")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert!(r.text().await.unwrap().contains("swagger"));
    let (s, doc) = app.get("/api/openapi.json").await;
    assert_eq!(s, 200);
    assert!(doc["openapi"].as_str().unwrap().starts_with("3.1"));
    // Every response carries a request id.
    let r = app.client.get(app.url("/healthz")).send().await.unwrap();
    assert!(r.headers().contains_key("x-request-id"));
    app.shutdown().await;
}
