//! Lists and deletion (issue 14, item 1): every list is the same envelope,
//! newest first, paged by an opaque cursor; deleting a dataset removes its
//! rollouts, models, policies and their finished jobs, and deleting
//! anything an unfinished job uses is a 409 naming the job.

use std::time::Duration;

use serde_json::{Value, json};

use crate::helpers::{TestApp, spawn_app, spawn_app_with, trajectory};

async fn dataset_with_rollouts(app: &TestApp) -> (String, Vec<String>) {
    let ds = app.create_dataset().await;
    let mut rollouts = Vec::new();
    for r in 0..2 {
        let (s, b) = app
            .post(
                &format!("/v1/datasets/{ds}/rollouts"),
                &trajectory(20, r + 1),
            )
            .await;
        assert_eq!(s, 201, "{b}");
        rollouts.push(b["id"].as_str().unwrap().to_string());
    }
    (ds, rollouts)
}

async fn count(app: &TestApp, table: &str) -> i64 {
    sqlx::query_scalar(&format!("SELECT COUNT(*) FROM {table}"))
        .fetch_one(app.store.pool())
        .await
        .unwrap()
}

async fn delete(app: &TestApp, path: &str) -> (u16, Value) {
    let r = app.client.delete(app.url(path)).send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json::<Value>().await.unwrap_or(Value::Null))
}

#[tokio::test]
async fn lists_page_newest_first_with_a_cursor() {
    let app = spawn_app().await;
    let mut made = Vec::new();
    for _ in 0..5 {
        made.push(app.create_dataset().await);
    }
    made.reverse();
    let mut seen = Vec::new();
    let mut path = "/v1/datasets?limit=2".to_string();
    let mut pages = 0;
    loop {
        let (s, page) = app.get(&path).await;
        assert_eq!(s, 200, "{page}");
        pages += 1;
        let items = page["items"].as_array().unwrap();
        assert!(items.len() <= 2, "{page}");
        seen.extend(items.iter().map(|d| d["id"].as_str().unwrap().to_string()));
        match page["next_cursor"].as_str() {
            Some(c) => path = format!("/v1/datasets?limit=2&cursor={c}"),
            None => break,
        }
    }
    assert_eq!(pages, 3);
    assert_eq!(seen, made, "every dataset once, newest first");
    for bad in [
        "/v1/datasets?limit=0",
        "/v1/datasets?limit=1001",
        "/v1/datasets?cursor=nope",
        "/v1/models?dataset_id=nope",
        "/v1/policies?model_id=%7Bx%7D",
        "/v1/experiments?status=bogus",
    ] {
        let (s, b) = app.get(bad).await;
        assert_eq!(s, 400, "{bad}: {b}");
        assert_eq!(b["error"]["code"], "invalid_query", "{bad}: {b}");
    }
    for list in [
        "/v1/models",
        "/v1/policies",
        "/v1/experiments",
        "/v1/studies",
        "/v1/jobs",
    ] {
        let (s, b) = app.get(list).await;
        assert_eq!(s, 200, "{list}: {b}");
        assert_eq!(b["items"], json!([]), "{list}: {b}");
    }
    app.shutdown().await;
}

#[tokio::test]
async fn deleting_a_dataset_cascades() {
    let app = spawn_app().await;
    let (ds, rollouts) = dataset_with_rollouts(&app).await;
    let hyp = json!({"lengthscales": [2.0, 1.5, 1.5, 3.0], "signal_std": 0.5, "noise_std": 0.01});
    let m = app.import_integral_model(&ds, &hyp).await;
    let model = m["id"].as_str().unwrap().to_string();
    let (s, acc) = app
        .post(
            "/v1/policies/optimize",
            &json!({"model_id": model, "policy": {"type": "rbf", "centres": 3},
                    "cost": {"type": "pendulum"},
                    "initial": {"mean": [0.0, 0.0], "cov": [[0.01, 0.0], [0.0, 0.01]]},
                    "horizon": 4, "budget": {"line_searches": 2}}),
        )
        .await;
    assert_eq!(s, 202, "{acc}");
    let opt_job = acc["job"]["id"].as_str().unwrap().to_string();
    let job = app.wait_job(&opt_job, Duration::from_secs(300)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let policy = job["result"]["policy_id"].as_str().unwrap().to_string();

    // The new lists, with their filters.
    let (_, ms) = app.get(&format!("/v1/models?dataset_id={ds}")).await;
    assert_eq!(ms["items"][0]["id"], model.as_str(), "{ms}");
    let (_, ms) = app.get("/v1/models?method=standard").await;
    assert_eq!(ms["items"], json!([]), "{ms}");
    let (_, ps) = app.get(&format!("/v1/policies?model_id={model}")).await;
    assert_eq!(ps["items"][0]["id"], policy.as_str(), "{ps}");
    let (_, ps) = app.get("/v1/policies?type=linear").await;
    assert_eq!(ps["items"], json!([]), "{ps}");

    // A rollout a model is trained on cannot go: the model names it.
    let (s, b) = delete(&app, &format!("/v1/datasets/{ds}/rollouts/{}", rollouts[0])).await;
    assert_eq!(s, 409, "{b}");
    assert!(
        b["error"]["message"].as_str().unwrap().contains(&model),
        "{b}"
    );
    // A finished optimisation job can go; its policy forgets it.
    assert_eq!(delete(&app, &format!("/v1/jobs/{opt_job}")).await.0, 204);
    let (_, p) = app.get(&format!("/v1/policies/{policy}")).await;
    assert!(p["job_id"].is_null(), "{p}");

    let (s, b) = delete(&app, &format!("/v1/datasets/{ds}")).await;
    assert_eq!(s, 204, "{b}");
    for path in [
        format!("/v1/datasets/{ds}"),
        format!("/v1/models/{model}"),
        format!("/v1/policies/{policy}"),
        format!("/v1/datasets/{ds}/rollouts/{}", rollouts[1]),
    ] {
        assert_eq!(app.get(&path).await.0, 404, "{path}");
    }
    for table in ["datasets", "rollouts", "models", "policies", "jobs"] {
        assert_eq!(count(&app, table).await, 0, "{table}");
    }
    assert_eq!(delete(&app, &format!("/v1/datasets/{ds}")).await.0, 404);
    app.shutdown().await;
}

/// With no workers the training job stays queued: everything it uses is
/// kept, and each refusal names the job.
#[tokio::test]
async fn deleting_what_an_unfinished_job_uses_is_a_conflict() {
    let app = spawn_app_with(|c| c.workers = Some(0)).await;
    let (ds, rollouts) = dataset_with_rollouts(&app).await;
    let (s, acc) = app
        .post(
            "/v1/models",
            &json!({"dataset_id": ds, "method": "standard"}),
        )
        .await;
    assert_eq!(s, 202, "{acc}");
    let model = acc["model"]["id"].as_str().unwrap().to_string();
    let job = acc["job"]["id"].as_str().unwrap().to_string();
    for path in [
        format!("/v1/datasets/{ds}"),
        format!("/v1/models/{model}"),
        format!("/v1/jobs/{job}"),
    ] {
        let (s, b) = delete(&app, &path).await;
        assert_eq!(s, 409, "{path}: {b}");
        assert!(
            b["error"]["message"].as_str().unwrap().contains(&job),
            "{path}: {b}"
        );
    }
    let (s, _) = app
        .post(&format!("/v1/jobs/{job}/cancel"), &json!({}))
        .await;
    assert_eq!(s, 200);
    // A finished job that is a model's goes with the model, not alone.
    let (s, b) = delete(&app, &format!("/v1/jobs/{job}")).await;
    assert_eq!(s, 409, "{b}");
    assert!(
        b["error"]["message"].as_str().unwrap().contains(&model),
        "{b}"
    );
    assert_eq!(delete(&app, &format!("/v1/models/{model}")).await.0, 204);
    assert_eq!(app.get(&format!("/v1/jobs/{job}")).await.0, 404);
    // No model uses the rollouts now.
    let r = &rollouts[0];
    assert_eq!(
        delete(&app, &format!("/v1/datasets/{ds}/rollouts/{r}"))
            .await
            .0,
        204
    );
    let (_, rs) = app.get(&format!("/v1/datasets/{ds}/rollouts")).await;
    assert_eq!(rs["items"].as_array().unwrap().len(), 1, "{rs}");
    assert_eq!(delete(&app, &format!("/v1/datasets/{ds}")).await.0, 204);
    for table in ["datasets", "rollouts", "models", "jobs"] {
        assert_eq!(count(&app, table).await, 0, "{table}");
    }
    app.shutdown().await;
}
