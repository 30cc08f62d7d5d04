//! Policies over HTTP: optimise on a model (a job with progress), read,
//! act within the bounds, predict H steps under the policy.

use serde_json::{Value, json};

use crate::helpers::{TestApp, spawn_app, trajectory};

async fn imported_model(app: &TestApp) -> (String, String) {
    let ds = app.create_dataset().await;
    for r in 0..2 {
        let (s, b) = app
            .post(
                &format!("/v1/datasets/{ds}/rollouts"),
                &trajectory(20, r + 1),
            )
            .await;
        assert_eq!(s, 201, "{b}");
    }
    let hyp = json!({"lengthscales": [2.0, 1.5, 1.5, 3.0], "signal_std": 0.5, "noise_std": 0.01});
    let m = app.import_integral_model(&ds, &hyp).await;
    (ds, m["id"].as_str().unwrap().to_string())
}

fn x0() -> Value {
    json!({"mean": [0.0, 0.0], "cov": [[0.01, 0.0], [0.0, 0.01]]})
}

#[tokio::test]
async fn optimize_act_and_predict_under_policy() {
    let app = spawn_app().await;
    let (_, model) = imported_model(&app).await;
    for (kind, extra) in [
        ("rbf", json!({"type": "rbf", "centres": 4})),
        ("linear", json!({"type": "linear"})),
    ] {
        let job = app
            .run_job(
                "/v1/policies/optimize",
                &json!({"model_id": model, "policy": extra, "cost": {"type": "pendulum"},
                        "initial": x0(), "horizon": 8, "budget": {"line_searches": 4}}),
            )
            .await;
        assert_eq!(job["progress"]["stage"], "optimising", "{job}");
        let value = job["result"]["value"].as_f64().unwrap();
        let initial = job["result"]["initial_value"].as_f64().unwrap();
        assert!(value <= initial + 1e-12, "optimisation made J worse: {job}");
        // Predicted cost per step, t = 0 … H.
        assert_eq!(job["result"]["predicted_cost"].as_array().unwrap().len(), 9);
        let pid = job["result"]["policy_id"].as_str().unwrap().to_string();

        let (s, p) = app.get(&format!("/v1/policies/{pid}")).await;
        assert_eq!(s, 200, "{p}");
        assert_eq!(p["type"], kind);
        assert_eq!(p["action_bounds"], json!([3.0]));
        assert!((p["summary"]["value"].as_f64().unwrap() - value).abs() < 1e-12);

        for state in [[0.0, 0.0], [1.0, 3.0], [-5.0, 100.0]] {
            let (s, a) = app
                .post(&format!("/v1/policies/{pid}/act"), &json!({"state": state}))
                .await;
            assert_eq!(s, 200, "{a}");
            let u = a["action"][0].as_f64().unwrap();
            assert!(u.abs() <= 3.0 + 1e-12, "action {u} outside the bound");
        }
        let (s, e) = app
            .post(&format!("/v1/policies/{pid}/act"), &json!({"state": [0.0]}))
            .await;
        assert_eq!(
            (s, e["error"]["code"].as_str()),
            (422, Some("invalid_shape")),
            "{e}"
        );

        let (s, h) = app
            .post(
                &format!("/v1/models/{model}/predict"),
                &json!({"initial": x0(), "horizon": 8, "policy_id": pid}),
            )
            .await;
        assert_eq!(s, 200, "{h}");
        assert_eq!(h["steps"].as_array().unwrap().len(), 8);
        assert_eq!(h["actions"].as_array().unwrap().len(), 8);
        // The same trajectory the optimiser reported (cost per step agrees).
        let c: Vec<f64> = h["cost"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let r: Vec<f64> = job["result"]["predicted_cost"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        for (a, b) in c.iter().zip(&r) {
            assert!((a - b).abs() < 1e-9, "{c:?} vs {r:?}");
        }

        // Warm start from it.
        let job2 = app.run_job("/v1/policies/optimize", &json!({"model_id": model, "policy": extra, "cost": {"type": "pendulum"},
                        "initial": x0(), "horizon": 8, "budget": {"line_searches": 2}, "warm_start_policy_id": pid})).await;
        assert!(
            (job2["result"]["initial_value"].as_f64().unwrap() - value).abs() < 1e-9,
            "{job2}"
        );
    }
    app.shutdown().await;
}

#[tokio::test]
async fn bad_policy_requests() {
    let app = spawn_app().await;
    let (_, model) = imported_model(&app).await;
    let missing = uuid::Uuid::now_v7();
    let ok = json!({"model_id": model, "policy": {"type": "rbf"}, "cost": {"type": "pendulum"}, "initial": x0(), "horizon": 5});
    let with = |k: &str, v: Value| {
        let mut b = ok.clone();
        b[k] = v;
        b
    };
    let cases = vec![
        (
            "unknown model",
            with("model_id", json!(missing)),
            404,
            "not_found",
            "model",
        ),
        (
            "unknown policy type",
            with("policy", json!({"type": "mlp"})),
            422,
            "invalid_field",
            "policy",
        ),
        (
            "horizon over limit",
            with("horizon", json!(100000)),
            422,
            "limit_exceeded",
            "horizon",
        ),
        (
            "zero horizon",
            with("horizon", json!(0)),
            422,
            "invalid_value",
            "horizon",
        ),
        (
            "initial wrong dim",
            with("initial", json!({"mean": [0.0], "cov": [[1.0]]})),
            422,
            "invalid_shape",
            "initial.mean",
        ),
        (
            "initial not psd",
            with(
                "initial",
                json!({"mean": [0.0, 0.0], "cov": [[1.0, 3.0], [3.0, 1.0]]}),
            ),
            422,
            "not_psd",
            "initial.cov",
        ),
        (
            "cost target wrong dim",
            with(
                "cost",
                json!({"type": "saturating", "target": [0.0], "width": 1.0}),
            ),
            422,
            "invalid_shape",
            "cost.target",
        ),
        (
            "cost width negative",
            with(
                "cost",
                json!({"type": "saturating", "target": [0.0, 3.0], "width": -1.0}),
            ),
            422,
            "invalid_value",
            "cost.width",
        ),
        (
            "cost angle out of range",
            with("cost", json!({"type": "pendulum", "angle": 7})),
            422,
            "invalid_spec",
            "cost",
        ),
        (
            "unknown warm start",
            with("warm_start_policy_id", json!(missing)),
            404,
            "not_found",
            "policy",
        ),
        (
            "too many centres",
            with("policy", json!({"type": "rbf", "centres": 100000})),
            422,
            "limit_exceeded",
            "policy.centres",
        ),
    ];
    for (name, body, status, code, mentions) in cases {
        let (s, b) = app.post("/v1/policies/optimize", &body).await;
        assert_eq!(s, status, "{name}: {b}");
        assert_eq!(b["error"]["code"], code, "{name}: {b}");
        let msg = b["error"]["message"].as_str().unwrap_or("");
        assert!(
            msg.contains(mentions),
            "{name}: {msg:?} should mention {mentions:?}"
        );
    }
    let (s, _) = app
        .post(
            &format!("/v1/policies/{missing}/act"),
            &json!({"state": [0.0, 0.0]}),
        )
        .await;
    assert_eq!(s, 404);
    let (_, jobs) = app.get("/v1/jobs").await;
    assert_eq!(
        jobs["items"].as_array().unwrap().len(),
        0,
        "no job was queued"
    );
    app.shutdown().await;
}
