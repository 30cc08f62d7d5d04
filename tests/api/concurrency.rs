//! Concurrency: many uploads and status polls while a training job runs.
//! Nothing is lost and no SQLITE_BUSY (or any 5xx) reaches a client.

use std::time::{Duration, Instant};

use serde_json::json;

use crate::helpers::{spawn_app, trajectory};

#[tokio::test]
async fn uploads_and_polls_during_training() {
    let app = spawn_app().await;
    let ds = app.create_dataset().await;
    for i in 0..4 {
        let (s, b) = app
            .post(&format!("/v1/datasets/{ds}/rollouts"), &trajectory(40, i))
            .await;
        assert_eq!(s, 201, "{b}");
    }
    let (s, acc) = app
        .post(
            "/v1/models",
            &json!({"dataset_id": ds, "method": "standard", "training": {"max_iters": 200}}),
        )
        .await;
    assert_eq!(s, 202, "{acc}");
    let job = acc["job"]["id"].as_str().unwrap().to_string();

    let uploaders = 8;
    let per = 10;
    let mut tasks = Vec::new();
    for w in 0..uploaders {
        let client = app.client.clone();
        let url = app.url(&format!("/v1/datasets/{ds}/rollouts"));
        let job_url = app.url(&format!("/v1/jobs/{job}"));
        tasks.push(tokio::spawn(async move {
            let mut slowest = Duration::ZERO;
            for k in 0..per {
                let body = trajectory(20, 1000 + (w * per + k) as u64);
                let r = client.post(&url).json(&body).send().await.unwrap();
                assert_eq!(r.status().as_u16(), 201, "{}", r.text().await.unwrap());
                let t = Instant::now();
                let r = client.get(&job_url).send().await.unwrap();
                assert_eq!(r.status().as_u16(), 200);
                slowest = slowest.max(t.elapsed());
            }
            slowest
        }));
    }
    let mut slowest = Duration::ZERO;
    for t in tasks {
        slowest = slowest.max(t.await.unwrap());
    }
    let (_, list) = app.get(&format!("/v1/datasets/{ds}/rollouts")).await;
    assert_eq!(list["items"].as_array().unwrap().len(), 4 + uploaders * per);
    let (_, d) = app.get(&format!("/v1/datasets/{ds}")).await;
    assert_eq!(d["n_transitions"], 4 * 40 + uploaders * per * 20);
    let j = app.wait_job(&job, Duration::from_secs(300)).await;
    assert_eq!(j["status"], "succeeded", "{j}");
    // The model trained on the snapshot taken when it was created.
    assert_eq!(j["result"]["n"], 160);
    // Status polls stay fast while the worker computes (generous bound for a loaded CI box).
    assert!(slowest < Duration::from_secs(2), "slowest poll {slowest:?}");
    app.shutdown().await;
}
