//! Experiments over HTTP: a small learning loop on the simulated pendulum,
//! with progress observed while it runs, the report, the stored rollouts,
//! models and policies, and the plot.

use std::time::{Duration, Instant};

use serde_json::json;

use crate::helpers::spawn_app;

#[tokio::test]
async fn pendulum_experiment_end_to_end() {
    let app = spawn_app().await;
    let (s, acc) = app
        .post(
            "/v1/experiments",
            &json!({"system": "pendulum", "method": "integral", "iterations": 2, "seed": 3,
                    "horizon": 15, "centres": 5,
                    "policy_budget": {"line_searches": 5, "evaluations": 12},
                    "train_budget": {"line_searches": 30}}),
        )
        .await;
    assert_eq!(s, 202, "{acc}");
    let exp = acc["experiment"]["id"].as_str().unwrap().to_string();
    let job = acc["job"]["id"].as_str().unwrap().to_string();
    assert_eq!(acc["experiment"]["status"], "queued");

    // Watch it run: progress appears while the job is running.
    let start = Instant::now();
    let mut seen_progress = Vec::new();
    let done = loop {
        let (_, j) = app.get(&format!("/v1/jobs/{job}")).await;
        if j["status"] == "running" && j["progress"].is_object() {
            seen_progress.push(j["progress"]["stage"].as_str().unwrap_or("").to_string());
        }
        if matches!(
            j["status"].as_str(),
            Some("succeeded" | "failed" | "cancelled")
        ) {
            break j;
        }
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "experiment too slow: {j}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(done["status"], "succeeded", "{done}");
    // Progress is written while running (at most every progress interval)
    // and with the commit; a fast run may finish between two polls.
    assert!(
        done["progress"]["stage"].is_string(),
        "no progress recorded: {done}"
    );
    eprintln!(
        "experiment took {:?}; stages seen: {:?}",
        start.elapsed(),
        seen_progress
    );

    let (s, e) = app.get(&format!("/v1/experiments/{exp}")).await;
    assert_eq!(s, 200);
    assert_eq!(e["status"], "succeeded");
    let its = e["report"]["iterations"].as_array().expect("iterations");
    assert_eq!(its.len(), 2);
    for it in its {
        assert!(it["actual_cost_to_go"].as_f64().unwrap().is_finite());
        assert!(it["predicted_cost_to_go"].as_f64().unwrap().is_finite());
    }
    let (s, r) = app.get(&format!("/v1/experiments/{exp}/report")).await;
    assert_eq!(s, 200);
    assert_eq!(r["iterations"], e["report"]["iterations"]);

    // Every rollout, model and policy is stored and usable.
    let ds = e["dataset_id"].as_str().unwrap();
    let (_, rs) = app.get(&format!("/v1/datasets/{ds}/rollouts")).await;
    assert_eq!(rs.as_array().unwrap().len(), 3, "1 random + 2 iterations");
    let stored = e["report"]["stored"].as_array().unwrap();
    assert_eq!(stored.len(), 2);
    let last = &stored[1];
    let (s, m) = app
        .get(&format!(
            "/v1/models/{}",
            last["model_id"].as_str().unwrap()
        ))
        .await;
    assert_eq!(s, 200, "{m}");
    assert_eq!(m["status"], "ready");
    assert_eq!(m["method"], "integral");
    assert_eq!(m["rollout_ids"].as_array().unwrap().len(), 2);
    let pid = last["policy_id"].as_str().unwrap();
    let (s, a) = app
        .post(
            &format!("/v1/policies/{pid}/act"),
            &json!({"state": [0.0, 0.0]}),
        )
        .await;
    assert_eq!(s, 200, "{a}");
    // The stored model and policy reproduce the report's prediction.
    let (s, h) = app
        .post(
            &format!("/v1/models/{}/predict", last["model_id"].as_str().unwrap()),
            &json!({"initial": {"mean": [0.0, 0.0], "cov": [[0.01, 0.0], [0.0, 0.01]]},
                    "horizon": 15, "policy_id": pid}),
        )
        .await;
    assert_eq!(s, 200, "{h}");
    let want = its[1]["predicted_cost_mean"].as_array().unwrap();
    let got = h["cost"].as_array().unwrap();
    assert_eq!(want.len(), got.len());
    for (w, g) in want.iter().zip(got) {
        let (w, g) = (w.as_f64().unwrap(), g.as_f64().unwrap());
        assert!(
            (w - g).abs() < 1e-6 * (1.0 + w.abs()),
            "report {w} vs stored model {g}"
        );
    }

    let r = app
        .client
        .get(app.url(&format!("/v1/experiments/{exp}/plot.svg")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(r.headers()["content-type"], "image/svg+xml");
    assert!(r.text().await.unwrap().contains("<svg"));
    app.shutdown().await;
}

#[tokio::test]
async fn experiment_bad_input_and_cancel() {
    let app = spawn_app().await;
    for (body, code, mentions) in [
        (
            json!({"system": "rocket", "method": "standard", "iterations": 1}),
            "invalid_value",
            "system",
        ),
        (
            json!({"system": "pendulum", "method": "standard", "iterations": 0}),
            "invalid_value",
            "iterations",
        ),
        (
            json!({"system": "pendulum", "method": "standard", "iterations": 1000}),
            "limit_exceeded",
            "iterations",
        ),
        (
            json!({"system": "pendulum", "method": "standard", "iterations": 1, "horizon": 100000}),
            "limit_exceeded",
            "horizon",
        ),
        (
            json!({"system": "pendulum", "method": "magic", "iterations": 1}),
            "invalid_field",
            "method",
        ),
    ] {
        let (s, b) = app.post("/v1/experiments", &body).await;
        assert_eq!(s, 422, "{b}");
        assert_eq!(b["error"]["code"], code, "{b}");
        assert!(
            b["error"]["message"].as_str().unwrap().contains(mentions),
            "{b}"
        );
    }
    let (_, jobs) = app.get("/v1/jobs").await;
    assert_eq!(jobs.as_array().unwrap().len(), 0);

    // Cancel a running experiment: the numerics stop at the next check.
    let (s, acc) = app
        .post(
            "/v1/experiments",
            &json!({"system": "pendulum", "method": "standard", "iterations": 20}),
        )
        .await;
    assert_eq!(s, 202, "{acc}");
    let job = acc["job"]["id"].as_str().unwrap().to_string();
    let start = Instant::now();
    loop {
        let (_, j) = app.get(&format!("/v1/jobs/{job}")).await;
        if j["status"] == "running" {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(30), "{j}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let (s, j) = app
        .post(&format!("/v1/jobs/{job}/cancel"), &json!({}))
        .await;
    assert_eq!(s, 200, "{j}");
    assert_eq!(j["cancel_requested"], true);
    let j = app.wait_job(&job, Duration::from_secs(300)).await;
    assert_eq!(j["status"], "cancelled", "{j}");
    let exp = acc["experiment"]["id"].as_str().unwrap();
    let (s, e) = app.get(&format!("/v1/experiments/{exp}/report")).await;
    assert_eq!(s, 409, "{e}");
    app.shutdown().await;
}
